# Laid over the config of every IMC2025 dataset (pipeline.imc2025.run.dataset_config): a flat folder mixes
# several scenes and outliers, so the mapper keeps every model of at least three images (each is a cluster),
# retrieval does not join the pair graph's components into one (one component per place), and no relaxed
# pass: its low thresholds register images through wrong links (tests/test_mapping_robust.py), which a mixed
# folder has between its scenes, and on the IMC2025 mix of bench_imc2025.py it changed nothing.
pairs:
  retrieval:
    connect: false
mapping:
  multiple_models: true
  min_model_size: 3
  relaxed_pass: false
