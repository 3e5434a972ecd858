"""edgeq.runtime.cpu: the int8 instruction class from CPU flags (listings of real CPUs' /proc/cpuinfo)."""

from __future__ import annotations

import pytest

from edgeq.runtime import cpu

# flags as these CPUs list them (abridged to the ones that matter, plus neighbours that must not)
SAPPHIRE_RAPIDS = (
    "fpu sse2 ssse3 avx avx2 fma avx512f avx512bw avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8 avx_vnni"
)
ZEN4 = "sse2 ssse3 avx avx2 avx512f avx512bw avx512_vnni avx512_bf16"
ALDER_LAKE = "sse2 ssse3 avx avx2 avx_vnni"
SKYLAKE_SP = "sse2 ssse3 avx avx2 avx512f avx512bw avx512cd"
ZEN3 = "sse2 ssse3 sse4_1 avx avx2 fma sha_ni vaes"
WESTMERE = "sse2 ssse3 sse4_1 sse4_2"
CORTEX_A76 = (
    "fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp"
)
NEOVERSE_V1 = "fp asimd aes crc32 atomics fphp asimdhp asimdrdm asimddp sve i8mm bf16"
ARMV8_NO_DOT = "fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm dcpop"


@pytest.mark.parametrize(
    "flags, machine, want",
    [
        (SAPPHIRE_RAPIDS, "x86_64", "amx"),
        (ZEN4, "x86_64", "avx512-vnni"),
        (ALDER_LAKE, "x86_64", "avx-vnni"),
        (SKYLAKE_SP, "x86_64", "avx512"),
        (ZEN3, "x86_64", "avx2"),
        (WESTMERE, "x86_64", "none"),
        (CORTEX_A76, "aarch64", "arm-dotprod"),
        (NEOVERSE_V1, "aarch64", "arm-i8mm"),
        (ARMV8_NO_DOT, "aarch64", "none"),
        ("", "", "unknown"),
        ("", "aarch64", "none"),
    ],
)
def test_classify(flags: str, machine: str, want: str) -> None:
    assert cpu.classify(flags.split(), machine) == want
    assert want in cpu.CLASSES and want in cpu.DESCRIPTIONS


def test_saturating_classes_are_the_ones_without_int32_sums() -> None:
    assert cpu.saturates_u8s8("avx2") and cpu.saturates_u8s8("avx512")
    for cls in ("amx", "avx512-vnni", "avx-vnni", "arm-dotprod", "arm-i8mm", "unknown"):
        assert not cpu.saturates_u8s8(cls)


def test_read_cpuinfo_x86_and_arm(tmp_path) -> None:  # type: ignore[no-untyped-def]
    x86 = tmp_path / "x86"
    x86.write_text(
        "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n"
        f"flags\t\t: {ZEN3}\n\nprocessor\t: 1\nmodel name\t: other\nflags\t\t: {SAPPHIRE_RAPIDS}\n"
    )
    model, flags = cpu.read_cpuinfo(str(x86))
    assert model == "AMD EPYC 7B13" and cpu.classify(flags) == "avx2"
    arm = tmp_path / "arm"  # aarch64 lists Features per processor and often no model name
    arm.write_text(
        f"processor\t: 0\nBogoMIPS\t: 62.50\nFeatures\t: {CORTEX_A76}\nCPU implementer\t: 0x41\n"
        "CPU part\t: 0xd0b\n"
    )
    model, flags = cpu.read_cpuinfo(str(arm))
    assert model == "" and cpu.classify(flags, "aarch64") == "arm-dotprod"
    assert cpu.read_cpuinfo(str(tmp_path / "missing")) == ("", frozenset())
    big = tmp_path / "big"
    big.write_text("x" * 100 + "\n" + f"flags : {ZEN3}\n")
    assert cpu.read_cpuinfo(str(big), limit=50) == ("", frozenset())  # bounded read: the flags lie beyond it


def test_this_machine_has_a_class_and_a_line() -> None:
    cls = cpu.int8_class()
    info = cpu.isa_info()
    assert cls in cpu.CLASSES and info["int8_class"] == cls and info["description"] == cpu.DESCRIPTIONS[cls]
    assert cpu.isa_line().startswith(f"int8 class: {cls} (") and cls in cpu.cpu_label()
    assert info["int32_sums"] is (not cpu.saturates_u8s8(cls) and cls != "unknown")


def test_saturation_note_names_the_files_whose_numbers_change_on_this_class() -> None:
    w8 = {"precision": "int8-qdq", "calibration": {"activations": "uint8", "weights": "int8-sym"}}
    w7 = {
        "precision": "int8-qdq",
        "calibration": {"activations": "uint8", "weights": "int7-sym [-64, 64]", "reduce_range": True},
    }
    s8 = {"precision": "int8-qdq", "calibration": {"activations": "int8-sym", "weights": "int8-sym"}}
    qat7 = {
        "precision": "int8-qdq",
        "weights": "int8 per-channel symmetric [-64, 64]",
        "activations": "uint8 affine per-tensor",
    }
    assert (
        cpu.weight_bits(w8) == 8
        and cpu.weight_bits(w7) == 7
        and cpu.weight_bits(qat7) == 7
        and cpu.weight_bits({}) == 8
    )
    note = cpu.saturation_note("m.int8.onnx", w8, "openvino", "avx2")
    assert (
        note is not None and "'m.int8.onnx' has 8-bit weights" in note and "avx2" in note and "\n" not in note
    )
    assert cpu.saturation_note("m.int8.onnx", w8, "ort-int8", "avx512") is not None
    assert (
        cpu.saturation_note("m.int8.onnx", s8, "ort-int8", "avx2") is not None
    )  # measured: ORT's s8 files too
    assert (
        cpu.saturation_note("m.int8.onnx", s8, "openvino", "avx2") is not None
    )  # OpenVINO runs s8 as u8 + 128
    for info, backend, cls in (
        (w7, "openvino", "avx2"),
        (qat7, "ort-int8", "avx2"),
        (w8, "openvino", "amx"),
        (w8, "openvino", "arm-dotprod"),
        (w8, "trt-int8", "avx2"),
        ({"precision": "fp32"}, "openvino", "avx2"),
    ):
        assert cpu.saturation_note("m.int8.onnx", info, backend, cls) is None
