# The README quick start as one recipe, on the shipped model:  edgeq run examples/quickstart.yaml
# Sized to run in a few minutes on 2 cores; the README's commands and docs/results.md use --images 1000,
# --steps 50 and all 10 scenarios x 5 runs. Paths are relative to this file.
model: ../edgeq/zoo/fcn-160-4l.pt
summary: ../export/quickstart.summary.json

export:                       # edgeq export edgeq/zoo/fcn-160-4l.pt
  output: ../export/fcn-160-4l.onnx
  opset: 17

calibrate:                    # edgeq calibrate export/fcn-160-4l.onnx --images 32 --heldout 20
  images: 32                  # policy states (the CLI's default --data sim) -> export/fcn-160-4l.int8.onnx, then fidelity
  heldout: 20
  seed: 0

bench:                        # edgeq bench export/fcn-160-4l.int8.onnx --backend ort-int8,openvino
  backend: [ort-int8, openvino]
  steps: 20
  warmup: 3
  plot: ../export/quickstart.bench.png

evaluate:                     # edgeq evaluate export/fcn-160-4l.int8.onnx --backend ort-int8
  backend: ort-int8
  scenarios: [boxed-in, cube-block-2x2]
  runs: 1
