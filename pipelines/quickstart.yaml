# The README's main job: every kind of pipeline on a small simulated phantom study.
# Budget: <= 10 minutes end to end on 2 CPU cores (simulation, features, fits, report).
#   hybridforce study run pipelines/quickstart.yaml
name: quickstart
description: >-
  Hybrid pipelines (3D optical flow, surfaces, Boussinesq-Cerruti inversion with ridge and
  GP regression) against small SIAMCNN and DIFFCNN- models on a simulated silicone phantom
  at 32^3.

dataset:
  simulate:
    preset: phantom
    n_pairs: 400
    shape: [32, 32, 32]
    seed: 0

split:
  kind: random
  ratios: [0.8, 0.1, 0.1]
  seed: 0

pipelines:
  - name: flow_ridge
    description: optical-flow descriptors, ridge regression
    features: [flow]
    estimator: {ridge: {alpha: 1.0}}
  - name: flow_gp
    description: optical-flow descriptors, Gaussian process
    features: [flow]
    estimator: gaussian_process
  - name: flow_inversion
    description: optical-flow descriptors and the Boussinesq-Cerruti force inversion, ridge
    features: [flow, inversion]
    estimator: {ridge: {alpha: 1.0}}
  - name: surface_gp
    description: surface-registration descriptors, Gaussian process
    features: [surface]
    estimator: gaussian_process
  # Trained until early stopping (patience 6 epochs on the validation loss) within a
  # CPU-time budget; a network the budget stops is marked "not converged" in the results.
  - name: siamcnn
    description: SIAMCNN (two weight-shared 3D paths), width 6, until early stopping
    cnn: {architecture: siamcnn, width: 6, batch_size: 8, learning_rate: 1.0e-3,
          max_epochs: 100, patience: 6, lr_patience: 2, max_train_time_s: 360}
  - name: diffcnn_minus
    description: DIFFCNN- (one 3D path on deformed - reference), width 6, until early stopping
    cnn: {architecture: diffcnn_minus, width: 6, batch_size: 8, learning_rate: 1.0e-3,
          max_epochs: 100, patience: 6, lr_patience: 2, max_train_time_s: 300}

metrics:
  latency_pairs: 5

executor:
  kind: local
  workers: 2
  threads_per_worker: 1

report:
  enabled: true
