"""The peers' melanin absorption coefficients (RGB), per unit concentration and unit fiber radius.

Kept apart so that both the default fiber (:class:`hairjax.HairParams`) and the colour
functions (:mod:`hairjax._color`) read one copy (docs/models.md, melanin).
"""

# pbrt-v3 src/materials/hair.cpp and pbrt-v4 src/pbrt/bxdfs.cpp, SigmaAFromConcentration;
# Mitsuba 3 src/bsdfs/hair.cpp.
EUMELANIN_SIGMA_A = (0.419, 0.697, 1.37)
PHEOMELANIN_SIGMA_A = (0.187, 0.4, 1.05)

# Blender Cycles bsdf_principled_hair_sigma_from_concentration (kernel/closure/
# bsdf_principled_hair_chiang.h) and OSL sigma_from_concentration (node_principled_hair_bsdf.osl).
# They are pbrt's per pigment times 1.2073 (eumelanin) and 1.8333 (pheomelanin).
BLENDER_EUMELANIN_SIGMA_A = (0.506, 0.841, 1.653)
BLENDER_PHEOMELANIN_SIGMA_A = (0.343, 0.733, 1.924)

# pbrt-v3/v4's default hair: eumelanin concentration 1.3.
DEFAULT_EUMELANIN = 1.3
