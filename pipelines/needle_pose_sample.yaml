# Real OCT data on a fresh clone: the needle-pose study on the 50 needle volumes kept in the
# repository (data/needle-poses-sample/, MIT licence; every 100th of the public 5,000 by
# file name, see data/README.md). Same problem as needle_pose.yaml (the needle's 6-DoF pose
# against the zero-pose volume), with the needle pipelines only: a demo of real data end to
# end in about a minute, not a benchmark (30 training pairs).
#
#   hybridforce import needle_poses data/needle-poses-sample -o data/needle-sample.h5
#   hybridforce study run pipelines/needle_pose_sample.yaml --out reports/needle_pose_sample
name: needle_pose_sample
description: >-
  Needle pose from the 50 real OCT volumes in the repository: needle-surface registration
  (open3d ICP), needle geometry and artefact-band statistics with ridge and GP regression.
target: pose

dataset:
  path: data/needle-sample.h5

split:
  kind: random
  ratios: [0.6, 0.2, 0.2]
  seed: 0

pipelines:
  - name: registration_ridge
    description: ICP of the needle surface onto the zero pose, a linear frame calibration
    features: [{needle_pose: {families: [registration]}}]
    estimator: {ridge: {alpha: 1.0e-3}}
  - name: needle_ridge
    description: needle geometry, moments, ICP and artefact bands, ridge regression
    features: [needle_pose]
    estimator: {ridge: {alpha: 1.0}}
  - name: needle_gp
    description: needle geometry, moments, ICP and artefact bands, Gaussian process
    features: [needle_pose]
    estimator: gaussian_process
    std_calibration: validation

metrics:
  latency_pairs: 5

executor:
  kind: local
  workers: 2
  threads_per_worker: 1
  feature_chunk: 10

report:
  enabled: true
