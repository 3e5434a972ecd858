#!/usr/bin/env bash
# Build the TensorRT engines of one edgeq model ON the Jetson (engines and calibration caches
# are tied to this device and this TensorRT version: never copy them from another machine).
#
#   ./build_engine.sh MODEL.onnx [MODEL.int8.onnx] [CALIB_DIR]
#
#   MODEL.onnx        fp32 export (edgeq export)       -> MODEL.trt-fp16.engine
#                                                         MODEL.trt-int8.engine (implicit, calibrated here)
#   MODEL.int8.onnx   QDQ model (edgeq calibrate/qat)   -> MODEL.int8.trt-int8.engine (explicit)
#   CALIB_DIR         heightmaps (VPG log or .npz folder) for implicit INT8 [default: synthetic]
set -euo pipefail
fp32=${1:?usage: build_engine.sh MODEL.onnx [MODEL.int8.onnx] [CALIB_DIR]}
qdq=${2:-}
calib=${3:-}
edgeq=${EDGEQ:-edgeq}

"$edgeq" build-engine "$fp32" --precision fp16
if [ -n "$calib" ]; then
    "$edgeq" build-engine "$fp32" --precision int8 --int8-mode implicit --calib-images 500 --calib-data "$calib"
else
    "$edgeq" build-engine "$fp32" --precision int8 --int8-mode implicit --calib-images 500
fi
if [ -n "$qdq" ]; then
    "$edgeq" build-engine "$qdq" --precision int8 --int8-mode explicit
fi
# --calib-data recalibrates (replacing MODEL.trt-int8.calib); without it an existing cache is
# reused only if it still matches its sidecar (MODEL.trt-int8.calib.json).
# Optional: the same calibration cache drives trtexec (a second opinion on timings):
#   /usr/src/tensorrt/bin/trtexec --onnx="$fp32" --int8 --fp16 --calib="${fp32%.onnx}.trt-int8.calib" \
#       --shapes=heightmaps:16x4x160x160
