# The founding paper's phantom protocol on a CPU (Gessert et al., IJCARS 2018): ~6,600
# pairs, split 80/10/10, all five CNNs at the paper's layout (width 16, nine bottleneck
# blocks, Siamese paths joined after five) beside the hybrid pipelines -- at 32^3 instead of
# the paper's 64^3, so that every CNN trains until early stopping ends it.
# Budget: <= 90 minutes end to end on 2 CPU cores (AMX-BF16 Xeon; the 3D CNNs train under
# bfloat16 autocast there, precision: auto):
#   hybridforce study run pipelines/paper_phantom_32.yaml
#
# Sizing (one thread per CNN, CPU time measured at 32^3 with the training fast path):
#   per training pair  SIAMCNN 38 ms, DIFFCNN- 23 ms, DIFFCNN+ 21 ms, SURFCNN_MIP 4.6 ms,
#   SURFCNN_DEPTH 5.7 ms; per validation pair 12 / 8 / 6 / 1.6 / 2 ms
#   -> one epoch of 5,280 training + 660 validation pairs: 210 / 124 / 113 / 25 / 31 s.
#   simulation 32 ms and features (flow 33, surface 5, inversion 56 ms) per pair
#   -> ~7 minutes for 6,600 pairs on the two workers before the pipelines start.
# Each CNN stops after `patience` epochs without a better validation loss; the training
# budgets (max_train_time_s) are a safety net, flagged "budget" in results.json when they
# end a run: 17 epochs for SIAMCNN, 14-16 for the DIFFCNNs, 23-29 for the SURFCNNs.
# Worst case, every budget spent: SIAMCNN 60 min on one worker while the other trains the
# DIFFCNNs (30 + 30 min), then the SURFCNNs (12 min each, one per worker) and the hybrid
# fits (~3 min) -> ~75 min of pipelines after ~7 min of simulation and features, ~83 min
# with the report. Converging runs end sooner.
# Measured (one run, 2 cores, 72 min 41 s end to end with the data set cached): DIFFCNN-,
# SURFCNN_MIP and SURFCNN_DEPTH stopped by early stopping (17, 13 and 18 epochs); SIAMCNN
# (23 epochs, best at 21) and DIFFCNN+ (20 epochs, best at 20) were still improving when
# their budgets stopped them, so they are marked "not converged". Test MAE: surface_gp
# 4.35, flow_gp 5.57, flow_inversion 6.98, SIAMCNN 7.05, DIFFCNN+ 8.69, DIFFCNN- 8.86,
# flow_ridge 10.59, SURFCNN_DEPTH 10.92, SURFCNN_MIP 12.75 mN.
name: paper_phantom_32
description: >-
  The paper's phantom protocol (~6,600 pairs, 80/10/10) at 32^3 on a CPU: SIAMCNN,
  DIFFCNN-/+ and SURFCNN_MIP/DEPTH at the paper's layout, trained until early stopping,
  beside the hybrid pipelines (optical flow, surfaces, Boussinesq-Cerruti inversion with
  ridge and GP regression).

dataset:
  simulate:
    preset: phantom
    n_pairs: 6600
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
  - name: siamcnn
    description: SIAMCNN (two weight-shared 3D paths), paper layout, until early stopping
    cnn: {architecture: siamcnn, width: 16, batch_size: 16, learning_rate: 1.0e-3,
          max_epochs: 60, patience: 4, lr_patience: 2, max_train_time_s: 3600}
  - name: diffcnn_minus
    description: DIFFCNN- (one 3D path on deformed - reference), paper layout
    cnn: {architecture: diffcnn_minus, width: 16, batch_size: 16, learning_rate: 1.0e-3,
          max_epochs: 60, patience: 4, lr_patience: 2, max_train_time_s: 1800}
  - name: diffcnn_plus
    description: DIFFCNN+ (one 3D path on deformed + reference), paper layout
    cnn: {architecture: diffcnn_plus, width: 16, batch_size: 16, learning_rate: 1.0e-3,
          max_epochs: 60, patience: 4, lr_patience: 2, max_train_time_s: 1800}
  - name: surfcnn_mip
    description: SURFCNN_MIP (Siamese 2D paths on maximum-intensity projections)
    cnn: {architecture: surfcnn_mip, width: 16, batch_size: 16, learning_rate: 1.0e-3,
          max_epochs: 60, patience: 4, lr_patience: 2, max_train_time_s: 720}
  - name: surfcnn_depth
    description: SURFCNN_DEPTH (Siamese 2D paths on argmax-depth maps)
    cnn: {architecture: surfcnn_depth, width: 16, batch_size: 16, learning_rate: 1.0e-3,
          max_epochs: 60, patience: 4, lr_patience: 2, max_train_time_s: 720}

metrics:
  latency_pairs: 5

executor:
  kind: local
  workers: 2
  threads_per_worker: 1

report:
  enabled: true
