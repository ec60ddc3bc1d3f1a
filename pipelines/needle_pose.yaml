# Real OCT data: the 6-DoF pose of a needle tip from volumetric OCT (the 3DOCT 6DoF Pose
# Dataset, Laves et al., MIDL 2020, MIT licence; Thorlabs OCS1300SS, 512 x 64 x 64 voxels
# over about 3 x 3 x 3 mm). The data carry no force: the target is the hexapod's pose
# (tx, ty, tz in mm, rx, ry, rz in degrees), the estimation problem of deflection-based tool
# force sensing. Every volume is paired with the zero-pose volume (the first acquisition).
#
# Import the volumes first (the 1,000 shared ones, or your own copy of the public 5,000):
#   hybridforce import needle_poses ../shared/data/oct-needle-poses -o data/real/needle_poses.h5
#   hybridforce study run pipelines/needle_pose.yaml
# A run on the 1,000 volumes takes about 12 minutes on 2 CPU cores, most of it the flow on
# the tall 512-row volumes and the CNN. For a split by acquisition time (train on the
# earliest 80 %, test on the latest 10 %, drift included), set split.kind: time.
name: needle_pose
description: >-
  Needle pose from real OCT volumes: needle-surface registration (open3d ICP), needle
  geometry and artefact-band statistics with ridge and GP regression, 3D optical flow and
  surface descriptors, and a SIAMCNN, against the hexapod's pose.
target: pose

dataset:
  path: data/real/needle_poses.h5

split:
  kind: random
  ratios: [0.8, 0.1, 0.1]
  seed: 0

# The GP pipelines rescale their predictive std on the validation split
# (std_calibration: validation), so that the 2-sigma band is calibrated on pairs the GP did
# not see (without it: 2-sigma coverage 0.917 for needle_gp on the test split).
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
  - name: flow_ridge
    description: optical-flow descriptors (two coarse levels), ridge regression
    features: [{flow: {flow_params: {iterations: [4, 4, 0, 0]}}}]
    estimator: {ridge: {alpha: 1.0}}
  - name: flow_gp
    description: optical-flow descriptors (two coarse levels), Gaussian process
    features: [{flow: {flow_params: {iterations: [4, 4, 0, 0]}}}]
    estimator: gaussian_process
    std_calibration: validation
  - name: surface_gp
    description: surface-registration descriptors, Gaussian process
    features: [surface]
    estimator: gaussian_process
    std_calibration: validation
  # The volumes are area-averaged to 32 x 16 x 16 before the network (input_shape): at the
  # full 512 x 64 x 64 a CPU trains far too slowly, and at 64 x 32 x 32 (32 s per epoch)
  # the network was still improving when a 9-minute budget ended it after 17 epochs.
  # Trained until early stopping (patience 4) within a 9-minute budget.
  - name: siamcnn
    description: SIAMCNN on volumes averaged to 32 x 16 x 16, width 6, until early stopping
    cnn: {architecture: siamcnn, width: 6, batch_size: 8, learning_rate: 1.0e-3,
          input_shape: [32, 16, 16], max_epochs: 100, patience: 4, lr_patience: 2,
          max_train_time_s: 540}

metrics:
  latency_pairs: 5

executor:
  kind: local
  workers: 2
  threads_per_worker: 1
  feature_chunk: 25

report:
  enabled: true
