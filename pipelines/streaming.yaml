# Streaming estimation: press-hold-release and sliding sequences, whole sequences held out,
# each pipeline's estimates Kalman-filtered per sequence in time order (the GP's predictive
# std is the measurement noise; the filter's noise levels and model-error std are calibrated
# against the truth of the validation sequences). results.json holds test (raw) and
# test_smoothed metrics with 2-sigma coverage.
#   hybridforce study run pipelines/streaming.yaml
name: streaming
description: >-
  Raw versus Kalman-smoothed force estimates on simulated indentation sequences.

dataset:
  simulate:
    preset: sequence
    shape: [32, 32, 32]
    seed: 0

split:
  kind: sequence
  ratios: [0.7, 0.1, 0.2]
  seed: 0

pipelines:
  - name: flow_gp_kalman
    description: optical flow, GP with predictive std, Kalman filter
    features: [flow]
    estimator: gaussian_process
    smoother: kalman
  - name: flow_ridge_kalman
    description: optical flow, ridge, Kalman filter with its default measurement noise
    features: [flow]
    estimator: ridge
    smoother: kalman
  - name: surface_gp_kalman
    features: [surface]
    estimator: gaussian_process
    smoother: kalman

metrics:
  coverage_sigma: 2.0

executor:
  kind: local
  workers: 2
  threads_per_worker: 1

report:
  enabled: true
