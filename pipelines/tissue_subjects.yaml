# The paper's porcine protocol: 17 subjects, whole subjects held out for the test set, so
# every test score is on tissue that no model has seen. On 2 CPU cores it takes under an
# hour, most of it the two CNNs' 30-minute training budgets.
#   hybridforce study run pipelines/tissue_subjects.yaml
name: tissue_subjects
description: >-
  Generalisation to unseen subjects: hybrid pipelines and SIAMCNN / DIFFCNN- on 17 simulated
  tissue subjects, split by subject (about 12 train, 2 val, 3 test).

dataset:
  simulate:
    preset: tissue
    n_pairs: 1700
    shape: [32, 32, 32]
    seed: 0

split:
  kind: subject
  ratios: [0.7, 0.1, 0.2]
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
    cnn: {architecture: siamcnn, width: 8, max_epochs: 30, max_train_time_s: 1800}
  - name: diffcnn_minus
    cnn: {architecture: diffcnn_minus, width: 8, max_epochs: 30, max_train_time_s: 1800}

executor:
  kind: local
  workers: 2
  threads_per_worker: 1

report:
  enabled: true
