# Every hyperparameter of the paper's protocol in one place (Sugawara et al.).
# Values the paper states are marked "paper"; the others are this project's choices.

kind: paper   # paper: trained on recorded sessions, the paper's protocol; general: on a simulated stream

data:
  dir: data/paper
  protocol: paper
  train_frames: 5120      # paper
  eval_frames: 498        # paper
  train_seed: 1           # motion, noise and ground truth of the training session
  eval_seed: 2            # a different session, not a split of the training one

simulator:                # overrides of maghand.sim.simulator.SimulatorConfig
  snr_db: 40.0            # reference SNR: sigma = 82 uV per channel (docs/simulator.md: what it means)
  noise_v: null           # or the noise sigma per channel in volts (overrides snr_db)
  device: null            # spread of the unit's imperfections (maghand.forward.device.DeviceSpread); null: ideal
  device_profile: null    # a device.json (reproduce/calibrate.py) to simulate, e.g. to train for one unit
  hand_side: right
  fingertip_mounting: nail

preprocess:
  history: 5              # paper: up to 5 previous frames
  history_padding: edge   # frames before the session start repeat the first frame

model:
  conv_filters: [224, 448, 896, 448]   # paper
  kernel_size: 2                        # paper: 2x2
  pooling: [average, max, null, null]   # paper: average after conv 1, max after conv 2
  padding: same                         # the only padding with which 4 layers fit a 6x6 grid
  dense_units: [512, 256]               # not given by the paper; the output layer follows
  n_markers: 7                          # input marker channels (recordings with another count are refused)
  temporal: raw_history                 # paper reading; alternative: shared_cnn
  conv: conv2d                          # conv2d, or matmul: the same convolutions as matrix products (bf16 path)

training:
  loss: mae               # paper
  optimizer: adam         # paper
  learning_rate: 0.001    # paper
  epochs: 400             # paper
  batch_size: 128         # not given by the paper; measured fastest per epoch on 2 CPU cores (benchmarks/bench_train.py)
  jit_compile: true       # XLA: about 1.8x faster than without on this machine
  precision: float32      # or mixed_bfloat16 (with model.conv matmul and no XLA: configs/paper_bf16.yaml)
  test_fraction: 0.1      # paper: 10% held out as the test set
  test_split: tail        # the last 10% of the session in time (see maghand.net.training)
  augment: none           # grid symmetries added to the training windows: none, rotations, mirror, d4
  seed: 0
