"""Fixtures of the backend tests: a tiny 160-px Q-network, its ONNX files, realistic scenes."""

from conftest_runtime import int8_path, onnx_path, scenes, spec, tiny  # noqa: F401
