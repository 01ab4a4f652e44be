"""Structure-from-Motion parts the stages share: fundamental matrices and similarity fits
(:mod:`~pipeline.sfm.geometry`), camera priors and grouping, the COLMAP database writer, the mapper (attempts,
merges, relaxed pass, bundle adjustments), model merging and principal-point refinement."""
