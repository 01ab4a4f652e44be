"""Image Matching Challenge metrics (IMC 2022-2025) and two-view pose / homography AUCs.

Modules: ``rotations`` (quaternions, relative poses, rotation / translation errors),
``imc2022`` (fundamental-matrix mAA), ``imc2023`` (pairwise relative-pose mAA),
``imc2024`` (camera-centre mAA after exhaustive Horn registration), ``imc2025``
(clustering + camera-centre score), ``twoview`` (MegaDepth/ScanNet pose AUC, HPatches
homography AUC) and ``tables`` (reading label / threshold / submission CSVs).
"""
