# The founding paper's phantom protocol (Gessert et al., IJCARS 2018): ~6,600 pairs at 64^3,
# split 80/10/10, all five CNNs at paper width beside the hybrid pipelines.
# Paper-scale CNN training needs a GPU (15-49 h per CNN on a 2-core CPU; minutes on an H100).
#   hybridforce study run pipelines/paper_phantom.yaml
name: paper_phantom
description: >-
  Reproduction of the paper's phantom table (SIAMCNN, DIFFCNN-/+, SURFCNN_MIP/DEPTH at
  width 16, 30 epochs) with the hybrid pipelines on the same split.

dataset:
  simulate:
    preset: phantom
    n_pairs: 6600
    shape: [64, 64, 64]
    seed: 0

split:
  kind: random
  ratios: [0.8, 0.1, 0.1]
  seed: 0

pipelines:
  - name: flow_ridge
    features: [flow]
    estimator: ridge
  - name: flow_gp
    features: [flow]
    estimator: gaussian_process
  - name: flow_inversion
    features: [flow, inversion]
    estimator: ridge
  - name: surface_gp
    features: [surface]
    estimator: gaussian_process
  - name: siamcnn
    cnn: {architecture: siamcnn, width: 16, max_epochs: 30}
  - name: diffcnn_minus
    cnn: {architecture: diffcnn_minus, width: 16, max_epochs: 30}
  - name: diffcnn_plus
    cnn: {architecture: diffcnn_plus, width: 16, max_epochs: 30}
  - name: surfcnn_mip
    cnn: {architecture: surfcnn_mip, width: 16, max_epochs: 30}
  - name: surfcnn_depth
    cnn: {architecture: surfcnn_depth, width: 16, max_epochs: 30}

executor:
  kind: local
  workers: 1
  threads_per_worker: 4

report:
  enabled: true
