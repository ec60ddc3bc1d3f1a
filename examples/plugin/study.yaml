# The example plugin's components beside built-ins, on a small simulated phantom (16^3).
#   .venv/bin/python -m pip install examples/plugin
#   .venv/bin/hybridforce study run examples/plugin/study.yaml --out reports/plugin_example
name: plugin_example
description: >-
  A researcher's own feature (axial_profile), estimator (bayesian_ridge) and network
  (tiny_pair_net) from the example plugin package, against built-in pipelines.
dataset:
  simulate: {preset: phantom, n_pairs: 120, shape: [24, 24, 24], seed: 0}
split: {kind: random, ratios: [0.7, 0.1, 0.2], seed: 0}
pipelines:
  - name: profile_bayes
    description: the plugin's feature and estimator
    features: [axial_profile]
    estimator: bayesian_ridge
  - name: surface_bayes
    description: a built-in feature with the plugin's estimator
    features: [surface]
    estimator: bayesian_ridge
  - name: surface_gp
    description: built-in surface descriptors, Gaussian process
    features: [surface]
    estimator: gaussian_process
  - name: tiny_net
    description: the plugin's network, trained by hybridforce's CNN estimator
    cnn: {architecture: tiny_pair_net, network_params: {channels: 8}, batch_size: 8,
          learning_rate: 3.0e-3, max_epochs: 30, patience: 5, max_train_time_s: 60}
metrics: {latency_pairs: 3}
report: {enabled: true}
