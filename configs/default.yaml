# Default configuration: every key documented, and the one source of the defaults and of what each key may hold.
# The bracket that opens each key's comment is its type and range, read by pipeline/config.py:
#   [bool], [text], [int LOW..HIGH], [number LOW..HIGH] (an empty bound: none), [one of a | b], [list of a | b];
#   a ? after the type allows null; the named bounds are count 10000000, side 32768, iters 100000000,
#   threads 1024, seed 2147483627 (OpenCV's and pycolmap's 32-bit seeds, less what mapping attempts add)
#   and week 604800 (seconds).
# Override any key from the command line with
#   python -m pipeline reconstruct ... --set section.key=value
# Another config file can start from this one and change a few keys (see fast_cpu.yaml, kaggle.yaml).

pairs:
  # Strategies, combined by union: exhaustive | retrieval | prematch | topics | file.
  strategies: [retrieval]  # [list of exhaustive | retrieval | prematch | topics | file]
  file: null               # [text?] strategy file: a pairs list ("name0 name1" per line, e.g. hloc's pairs.txt)
  # Below this many images every pair is matched (exhaustive), whatever `strategies` says.
  exhaustive_below: 20  # [int 0..count]
  retrieval:
    # Global VLAD descriptor over RootSIFT (vocabulary learned on the scene itself, no weights).
    top_k: 20              # [int 1..count] most similar images kept per image
    min_similarity: -1.0   # [number -1..1] top_k partners below this cosine similarity are dropped (-1: off)...
    max_extra: 0           # [int 0..count] ...and up to this many more per image above it are added (0: none)
    min_pairs_per_image: 5 # [int 0..count] every image keeps at least this many partners, whatever the threshold
    vocabulary_size: 32    # [int 1..4096] VLAD clusters (seeded k-means on the scene's own descriptors)
    max_size: 640          # [int 32..side] longest side at which retrieval features are computed
    max_keypoints: 1500  # [int 1..count]
    query_expansion: 6     # [int 0..count] average query expansion with this many nearest neighbours (0: off; at most (N-1)/4)
    connect: true          # [bool] join the pair graph's components by their most similar pair (one scene per folder;
                           # IMC2025 runs set it false: a mixed folder must not be forced into one graph)
  prematch:
    # Fast low-resolution SIFT on every pair; keeps pairs with enough MAGSAC inliers (cost ~N^2).
    max_size: 480  # [int 32..side]
    max_keypoints: 1000  # [int 1..count]
    min_inliers: 30  # [int 8..count]
    threshold_px: 1.5      # [number 1e-06..] MAGSAC threshold in pixels of the downscaled image
    max_iters: 1000  # [int 1..iters]
  topics:
    # TopicFM image-level topic covisibility sum_k theta_A[k] * theta_B[k] (needs matcher.topicfm.weights;
    # skipped with a warning without them).
    top_k: 10              # [int 1..count] pairs kept per image

matcher:
  # topicfm (needs weights) or sift. When topicfm's weights are missing the run falls back to
  # SIFT with one loud warning, recorded in the run summary.
  name: topicfm  # [one of topicfm | sift | hloc]
  # More matches per pair from the same matcher (pipeline/matchers/refine.py; not for hloc), united before verification:
  second_size: null  # [int? 32..side] also match every pair with its images at this longest side (up or down)
  crops: false       # [bool] also match each pair's covisible region (the box of its first verified matches), cut from
                     # both images and enlarged to the working size (at most 2x)
  topicfm:
    weights: weights/topicfm_fast.ckpt   # [text?] released checkpoint (topicfm_fast.ckpt / topicfm_plus.ckpt)
    variant: fast                        # [one of fast | plus] must agree with the checkpoint
    max_size: 1472                       # [int? 16..side] longest side fed to the network (the paper's IMC setting)
    match_threshold: 0.25                # [number 0..1] coarse dual-softmax confidence threshold (the authors' test setting)
    device: auto                         # [one of auto | cpu | cuda]
    precision: auto                      # [one of auto | fp32 | fp16 | bf16] pipeline/infra/hardware.py decides auto (logged once):
                                         # on CUDA fp16 where the GPU has tensor cores (T4, A100, H100), else
                                         # whichever of fp16 / fp32 it measures faster (P100); on a CPU bf16 where
                                         # bf16 products are native (AMX / AVX-512 BF16), else fp32. bf16 agrees
                                         # with fp32 closely (bench_topicfm.py --agreement; TopicFM-fast, fixture /
                                         # 1472x1104 texture: 95.7% / 98.9% of coarse matches kept, refined
                                         # keypoints moved by median 0.02 / 0.01 px) for ~1.8x less CPU time on
                                         # AMX. fp16 on a CPU, bf16 on a GPU before compute capability 8.0, or bf16
                                         # where torch cannot run it: one clear error before any work
    random_init: false                   # [bool] with weights: null, random published-width weights (benchmarks only)
    chunk_size: 1024                     # [int 1..count] rows per chunk of the memory-bounded coarse matching (same matches)
    allow_pickle: false                  # [bool] accept checkpoints that also pickle Python objects; unpickling runs
                                         # code from the file, so only for checkpoints you trust
  hloc:                     # matcher.name: hloc reads keypoints and matches another tool wrote (pipeline/matchers/hloc.py)
    features: null          # [text?] hloc's features.h5 (keypoints per image)
    matches: null           # [text?] hloc's matches.h5 (matches0 per pair)
  sift:
    max_size: 1600          # [int? 32..side] images are downscaled so the longest side is at most this
    max_keypoints: 8000  # [int 1..count]
    root_sift: true         # [bool] RootSIFT descriptors (L1-normalise, sqrt)
    upright: false          # [bool] descriptors along the image's x axis instead of each keypoint's orientation (COLMAP's
                            # upright option): not rotation invariant, so turned images are matched upright (orientation)
    ratio: 0.85             # [number 1e-06..1] Lowe ratio test threshold
    mutual: true            # [bool] keep only mutual nearest neighbours
    precision: auto         # [one of auto | fp32 | bf16] the descriptor search; every choice gives the same matches, only
                            # the time differs. auto: bf16 where bf16 products are native and faster (AMX; AVX-512
                            # BF16 measured once per process), else fp32 (pipeline/infra/hardware.py; logged once)
    device: auto            # [one of auto | cpu | cuda] where descriptor products run (auto: CUDA when present; extraction
                            # is OpenCV on the CPU either way)
    clahe: 0.0              # [number 0..40] contrast-limited histogram equalisation (8x8 tiles) before detection, with this clip
                            # limit (0: off): faint texture on dark, low-contrast objects gets keypoints and matches
    contrast_threshold: 0.0025  # [number 0..] OpenCV's (divided by 3 octave layers inside). The strongest max_keypoints are kept,
                                # so where an image has that many above 0.02 (COLMAP's default peak threshold)
                                # nothing changes; low-texture images get weaker ones instead of none
    backend: opencv         # [one of opencv | colmap] whose SIFT detects and describes: OpenCV's, or COLMAP's (pycolmap,
                            # peak threshold contrast_threshold / 3), which alone has the two options below
    affine_shape: false     # [bool] colmap backend: affine-covariant keypoint shapes (COLMAP's estimate_affine_shape)
    domain_size_pooling: false  # [bool] colmap backend: descriptors pooled over several patch sizes (COLMAP's DSP-SIFT)
    guided: false           # [bool] guided matching (COLMAP's guided_matching): after a MAGSAC fundamental matrix on the
                            # ratio-test matches (at least 8 inliers), each keypoint's match is searched again among the
                            # keypoints within guided_px of its epipolar line only, with the same ratio and mutual tests
    guided_px: 2.0          # [number 1e-06..] epipolar distance, in pixels of the working size (max_size)

orientation:
  # Images stored turned by 90/180/270 degrees (a camera held sideways, EXIF ignored) are found from SIFT matches
  # (each keypoint's orientation; pipeline/orientation.py) and matched upright by matchers that are not rotation
  # invariant (TopicFM); keypoints, COLMAP and the poses stay in the stored image frame. SIFT needs none of it.
  detect: true  # [bool]
  max_size: 640           # [int 32..side] longest side of the low-resolution SIFT used to find the turns
  max_keypoints: 2000  # [int 1..count]
  threshold_px: 1.5       # [number 1e-06..] MAGSAC threshold in pixels of that resolution
  min_inliers: 20         # [int 8..count] a pair says how its images are turned when it has this many verified matches...
  min_agreement: 0.7      # [number 0.25..1] ...and this share of them agree on one quarter turn

keypoints:
  # Detector-free (TopicFM) per-pair matches are merged into one keypoint set per image so tracks
  # form across pairs: each image's match positions are snapped to a grid of `cell_px` pixels
  # (original image pixels), and each occupied cell keeps its best-scored position. SIFT keypoints
  # are shared across pairs already and are not snapped (the matches file says which).
  cell_px: 1.0  # [number 1e-06..]

gps:
  # --model-out: where at least min_share of a model's registered images have EXIF GPS, the model is written in
  # metres, east-north-up around the first such image (a similarity from the camera centres to the GPS positions,
  # RANSAC over triples, then least squares on the images within max_error_m); where the positions do not agree
  # with the model it is written as it was. MODEL/gps.json says which, and each image's residual.
  align: true        # [bool]
  max_error_m: 10.0  # [number 0.001..] consumer GPS is good to a few metres
  min_share: 0.5     # [number 0..1]

masks:
  # COLMAP's masks: FOLDER/<image name>.png, black (0) where nothing may be detected or matched (a turntable, the
  # sky, a moving person), of the image's size; {dataset} and {scene} in the folder are the scene's. Matches with
  # an end on a masked pixel are dropped before the keypoints are merged, whatever the matcher, so no keypoint
  # or match of the database lies there. An image without a mask file is used whole.
  folder: null  # [text?]

verification:
  # Fundamental matrix per pair with OpenCV USAC_MAGSAC on the merged keypoints.
  threshold_px: 1.0       # [number 1e-06..] MAGSAC threshold in pixels of the original image (or see scale_threshold)
  scale_threshold: false  # [bool] true: threshold_px is in pixels of the matcher's working resolution (max_size)
  confidence: 0.9999  # [number 0..1]
  max_iters: 10000  # [int 1..iters]
  min_inliers: 15         # [int 8..count] pairs with fewer inliers are dropped
  draws: 1                # [int 1..20] MAGSAC runs per pair, the matches shuffled by seeds run.seed, run.seed+1, ...
                          # (seed 0: the stored order): the one with the most inliers is kept (the first on ties)

cameras:
  model: SIMPLE_RADIAL  # [one of SIMPLE_PINHOLE | PINHOLE | SIMPLE_RADIAL | RADIAL | OPENCV]
  # Which images share one camera (intrinsics refined jointly): auto | per_size | per_image.
  # auto: images with the same EXIF make/model/focal and size share one; images without EXIF share by
  # size when they come in at most 2 sizes (one capture), else every image has its own (a mixed folder).
  mode: auto  # [one of auto | per_size | per_image]
  # When cameras are shared, also map with per-image cameras (costs one more mapping). Where the per-image
  # focal lengths of a shared camera's images disagree (90th / 10th percentile above fallback_focal_spread:
  # cameras wrongly shared, e.g. two lenses of one image size without EXIF), keep that model when it
  # registers more images, or as many while the grouped mean reprojection error is above fallback_error_ratio
  # x its own. Where they agree (one camera, as grouped), keep it only when it registers fallback_min_gain
  # x the grouped count more images, and at least 2 more: one shared camera constrains the intrinsics better.
  fallback_per_image: true  # [bool]
  # ...when the grouped model gives a reason to doubt the grouping (doubt: its best model leaves images out, or
  # its images' own focal lengths, each refitted alone against the model's points, spread above
  # doubt_focal_spread within a shared camera: 1.000-1.022 on correctly shared scenes, 1.14-1.26 on two lenses
  # shared as one, bench/README.md), or always (the per-image mapping on every scene).
  fallback_when: doubt  # [one of doubt | always]
  doubt_focal_spread: 1.05  # [number 1..]
  fallback_error_ratio: 1.5  # [number 1..]
  fallback_focal_spread: 1.15  # [number 1..]
  fallback_min_gain: 0.25   # [number 0..]
  focal_prior: 1.2          # [number 0.001..] without EXIF: focal = focal_prior * max(width, height) (COLMAP's default)
  file: null                # [text?] known intrinsics: COLMAP's cameras.txt (one camera per image size) or a per-image CSV
                            # as IMC's calibration.csv (image or image_path, calibration_matrix); images of one known
                            # camera share it, and no per-image fallback is tried
  known: init               # [one of init | fixed] init: the known intrinsics are the start, refined; fixed: no bundle
                            # adjustment changes any camera's intrinsics (give every image's camera)

mapping:
  method: incremental       # [one of incremental | global] incremental (pycolmap.incremental_mapping) | global (pycolmap.global_mapping)
  grow_from: null           # [text?] a model (a sparse folder) made before from some of this scene's images: they keep its
                            # poses and intrinsics as the start, the others are registered into it, then one bundle
                            # adjustment (reconstruct --model-out MODEL sets it when MODEL holds the model of the same
                            # photo folder: photos added to the folder are added to the model)
  min_model_size: 3  # [int 2..count]
  multiple_models: true  # [bool]
  num_threads: 1            # [int -1..threads] 1: byte-identical reruns (COLMAP's multi-threaded bundle adjustment differs by ~1e-15)
  min_num_matches: 15  # [int 1..count]
  init_min_num_inliers: 50  # [int 1..count] mapper's minimum inliers for the initial pair
  abs_pose_min_num_inliers: 20  # [int 1..count]
  attempts: 1               # [int 1..20] incremental mappings with seeds run.seed, run.seed+1, ...: the best is kept
  merge_models: true        # [bool] merge every two models that align (shared images / verified matches): re-triangulate, BA
  merge:
    min_inliers: 12         # [int 3..count] correspondences agreeing with the similarity, and tracks spanning both parts, for a merge
    max_relative_error: 0.05  # [number 0.0001..1] alignment error allowed, as a share of the point's depth
  relaxed_pass: true        # [bool] then register leftover images into the best model with the relaxed thresholds below: it puts
                            # the rendered 16-view turntable rings, which the mapper leaves in pieces, in one model
                            # (bench/README.md, bench_fragments.py). It also registers images through links the merge
                            # rejects (tests/test_mapping_robust.py), so the IMC2025 profile turns it off
  relaxed:                  # (this also merges models that connect to the best one)
    min_num_matches: 1      # [int 1..count] verified pairs with fewer inliers are not used (1: every verified pair)
    abs_pose_min_num_inliers: 10  # [int 3..count]
    abs_pose_min_inlier_ratio: 0.1  # [number 0..1]
    abs_pose_max_error: 16.0  # [number 0.1..]
    max_reg_trials: 6  # [int 1..1000]
  final_ba: true            # [bool] then one more global bundle adjustment of the best model
  partition:                # scenes of more than `above` images are mapped in overlapping parts of about max_images
    above: 500              # [int 0..count] (0: never) each part alone (run.executor: ray: as Ray tasks), then joined:
    max_images: 150         # [int 10..count] aligned through their shared images, re-triangulated, one global BA
    overlap: 30             # [int 3..count] images each part takes in from its neighbours (bench/README.md, "Scale")
  principal_point:          # principal points: centre (COLMAP's default: every one stays at the image centre) |
    mode: where_determined  # [one of centre | where_determined | always] where_determined (last, per model, each shared camera's is refined where the model
                            # determines it, pipeline/principal_point.py; the others keep the centre) | always (the
                            # mapper and every bundle adjustment refine all of them: COLMAP's ba_refine_principal_point)
    max_sigma: 0.005        # [number 0..1] refined only if its BA-covariance 1-sigma (1 px keypoint noise, worst direction) is
                            # at most this share of the longest side (dev: Strecha 0.09%, templeSparseRing 2.75%)
    min_images: 3           # [int 2..count] cameras shared by fewer registered images keep the centre

imc2025:
  # IMC2025 flat folders (DIR/{train,test}/<dataset>/*, scenes and outlier images mixed): each dataset is
  # reconstructed as one scene with configs/profiles/imc2025.yaml laid over this config (several models kept,
  # pairs.retrieval.connect false); every model is a cluster (an image in several models goes to the largest),
  # the other images are outliers.
  min_cluster_size: 3       # [int 1..count] clusters with fewer images are written as outliers
  split_components: true    # [bool] map each connected component of the verified pair graph (pairs with at least
                            # mapping.min_num_matches inliers) on its own, so no weak link joins two places, with
                            # camera grouping and the normal pair selection per component (exhaustive below
                            # pairs.exhaustive_below; dev mix: 100 vs 93.3, 4-11% more time)

run:
  seed: 0  # [int 0..seed]
  colmap_log_level: 2     # [int 0..3] pycolmap's glog level: 0 info, 1 warnings, 2 errors only
  colmap_timeout_s: 3600  # [number? 1..week] every COLMAP call (database writing, each mapping) runs in a child process that is stopped
                          # past this many seconds (null: no limit); incremental mapping is also asked to finish by
                          # half of it, returning the models it has (the scene is then redone by the next run)
  executor: local         # [one of local | ray] pair matching: local (this process) | ray (Ray actors; see bench/README_ray.md)
  ray:                    # used with executor: ray
    address: null         # [text?] null: start a local Ray instance sized to this machine; else join it (e.g. "auto", "HOST:6379")
    num_workers: 2        # [int 1..threads] matcher actors, each holding its own loaded matcher (one per GPU for TopicFM)
    gpus_per_worker: 0.0  # [number 0..] GPUs reserved per actor (1.0: one GPU each; 0: CPU matching)
    cpus_per_worker: 1.0  # [number 0..] CPUs reserved per actor; also its torch/OpenCV thread count (at least 1)
    parallel_scenes: false  # [bool] with several scenes: the stages after matching run as Ray tasks, one scene each
    ship_images: false    # [bool] true: the driver reads each image once and sends it to the actors (no shared storage)
    chunk_pairs: 16       # [int 1..count] consecutive pairs an actor takes at a time (they share images: fewer decodes)
    inflight_per_worker: 4  # [int 1..threads] calls queued per actor
    max_restarts: 3       # [int 0..1000] a dead actor is replaced at most this many times per worker
    start_timeout_s: 600  # [number 1..week] the actors must be up by then
    stall_timeout_s: 3600 # [number 1..week] no pair coming back for this long is an error

fmatrix:
  # IMC2022 (python -m pipeline fmatrix): one F per test.csv pair, estimated on the raw matches.
  threshold_px: 0.15        # [number 1e-06..] the TopicFM paper's MAGSAC threshold for IMC2022
  confidence: 0.9999  # [number 0..1]
  max_iters: 20000  # [int 1..iters]
