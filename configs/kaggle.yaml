# Kaggle notebook settings: TopicFM on the GPU with the released checkpoint attached as a dataset.
base: default.yaml
matcher:
  name: topicfm
  topicfm:
    weights: /kaggle/input/topicfm-weights/topicfm_fast.ckpt
    variant: fast
    max_size: 1472
    device: auto      # cuda when the session has a GPU
    precision: auto   # fp16 on a T4 (tensor cores); on a P100 whichever of fp16 / fp32 runs faster
mapping:
  num_threads: 4
