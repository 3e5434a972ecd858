# The paper's study (Ferraro et al. 2022, Table 1 / Figure 7 / Table 2): the nine FCN
# configurations x 3 seeds, the paper's training scheme and a 6,000-iteration budget, each trial
# evaluated on edgeq's 10 scenarios and VPG's 11 test cases (5 runs each), fp32 and INT8, with
# its policy-state fidelity and a step benchmark. For a cluster (docs/sweeps.md):
#   ray start --head            # on the head node; `ray start --address HEAD:6379` on the others
#   edgeq sweep examples/study-paper.yaml --address auto -o /shared/studies/study-paper
# Cost: 27 trials x 6,000 iterations x ~0.7-2.8 s per iteration (docs/sweeps.md): about 30-125
# CPU-hours of training, plus ~1 h of stages per trial.
name: study-paper
output: ../studies/study-paper

grid:
  arch: [fcn-640-5l, fcn-320-5l, fcn-320-4l, fcn-160-5l, fcn-160-4l, fcn-160-3l, fcn-80-5l, fcn-80-4l, fcn-80-3l]
  seed: [0, 1, 2]

train:
  iterations: 6000
  checkpoint_every: 50
  snapshot_every: 500

evaluate:
  scenarios: [edgeq, vpg]
  runs: 5

calibrate:
  images: 1000               # the paper's calibration set size
  heldout: 100

bench:
  backend: [ort-fp32, ort-int8]
  steps: 50

resources:
  cpus-per-trial: 2
  max-failures: 3
