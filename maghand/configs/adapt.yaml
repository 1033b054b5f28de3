# Adaptation to one unit from its own unlabelled recordings (docs/calibration.md, "Learning from the unit's own
# recordings"): the committed generalist continued on the simulated stream, with part of every batch drawn from
# the unit's frames labelled by the refined fit where its residual says the physics explains the frame.
#   python reproduce/train.py --config configs/adapt.yaml --recording REC.h5 [REC2.h5 ...] --run NAME
base: general_finetune

training:
  learning_rate: 0.0002   # continuing a finished run
  warmup_batches: 50
  epochs: 6               # 614,400 windows, about 5 minutes on 2 CPU cores
  seed: 2                 # a stream neither earlier run saw
  initial_run: models/general
  recorded_fraction: 0.5  # half of every batch from the unit: the other half keeps what the stream taught
  label_max_residual: 3.0 # a frame the physics explains: the calibrated distortion threshold ...
  label_residual_quantile: 0.7  # ... or, on a unit the physics does not quite describe (its residual raised
                                # everywhere), its best-explained 70 %: lost fits and distortion stay out
