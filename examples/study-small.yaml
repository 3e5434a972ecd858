# A small study: 3 FCN configurations x 2 seeds, short runs.   edgeq sweep examples/study-small.yaml
# Sized for 2 cores in under 20 minutes (measured: 13 min, docs/sweeps.md): 6 trials of 300
# iterations of VPG's one-forward scheme, 2 at a time, each then evaluated (fp32 and INT8) on
# edgeq's 10 scenarios once and calibrated on 50 policy states. 300 iterations only show the start
# of learning; examples/study-paper.yaml is the paper's study. Paths are relative to this file.
name: study-small
output: ../studies/study-small

grid:
  arch: [fcn-80-3l, fcn-80-5l, fcn-160-4l]
  seed: [0, 1]

train:                       # any edgeq.train.TrainConfig field, shared by every trial
  iterations: 300
  target_network: false      # VPG's scheme: one 16-rotation forward per iteration (docs/training.md)
  replay_refresh_targets: false
  checkpoint_every: 50
  snapshot_every: 0

evaluate:                    # edgeq evaluate MODEL --scenarios ... --runs 1, fp32 ONNX and INT8
  scenarios: [edgeq]
  runs: 1

calibrate:                   # edgeq calibrate MODEL --images 50 --heldout 20 (policy states)
  images: 50
  heldout: 20

resources:
  cpus-per-trial: 1          # 2 trials at a time on 2 cores
  max-failures: 2
