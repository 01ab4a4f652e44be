# Fast CPU settings: SIFT at moderate resolution; good for laptops and CI.
base: default.yaml
matcher:
  name: sift
  sift:
    max_size: 1024
    max_keypoints: 4000
