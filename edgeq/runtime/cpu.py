"""The CPU's int8 instruction class: which int8 dot product the inference libraries can use here.

INT8 arithmetic differs by CPU class, not only its speed (docs/benchmarking.md, "CPU classes"):

- ``amx`` (Intel Sapphire Rapids and later: ``amx_int8`` tiles), ``avx512-vnni`` (Cascade Lake,
  Ice Lake, AMD Zen 4: ``avx512_vnni``), ``avx-vnni`` (Alder Lake and later: ``avx_vnni``): the
  u8 x s8 products of four neighbours are summed straight into int32 (VPDPBUSD), exact;
- ``avx512`` (Skylake-SP: AVX-512BW without VNNI), ``avx2`` (AMD Zen 1-3, Intel Haswell to Comet
  Lake), ``none`` on x86 (SSSE3/SSE4 only): VPMADDUBSW multiplies u8 x s8 and sums each *pair*
  into a saturating int16 before widening, so a pair whose sum exceeds 32767 is clipped
  (255 * 127 * 2 = 64770 can; 255 * 64 * 2 = 32640, 7-bit weights, cannot). ONNX Runtime and
  OpenVINO both take this path for uint8 (and OpenVINO for int8 activations, shifted to uint8);
- ``arm-i8mm`` (``i8mm``: SMMLA/UMMLA, Cortex-A710/X2, Neoverse V1/N2), ``arm-dotprod``
  (``asimddp``: SDOT/UDOT, Cortex-A76/A78, Neoverse N1): int8 products summed into int32, exact;
  ``none`` on ARM: NEON widening multiplies (int16 products, int32 sums, no saturation either);
- ``unknown``: the flags could not be read (macOS without ``sysctl``, other systems).

:func:`int8_class` reads ``/proc/cpuinfo`` (Linux, x86 ``flags`` / ARM ``Features``), or on
macOS ``sysctl``. Torch-free, Python 3.8 compatible, no third-party imports.
"""

from __future__ import annotations

import platform
import subprocess
from functools import lru_cache
from typing import Dict, FrozenSet, Iterable, Optional, Tuple

#: every class :func:`int8_class` returns, fastest int8 path first
CLASSES: Tuple[str, ...] = (
    "amx",
    "avx512-vnni",
    "avx-vnni",
    "avx512",
    "avx2",
    "arm-i8mm",
    "arm-dotprod",
    "none",
    "unknown",
)

#: one line per class: the instruction that multiplies int8 and how its sums are kept
DESCRIPTIONS: Dict[str, str] = {
    "amx": "AMX int8 tiles (TDPBUSD) and AVX-512 VNNI: int8 products summed into int32",
    "avx512-vnni": "AVX-512 VNNI (VPDPBUSD): u8 x s8 products summed into int32",
    "avx-vnni": "AVX-VNNI (VPDPBUSD on 256 bits): u8 x s8 products summed into int32",
    "avx512": "AVX-512BW without VNNI (VPMADDUBSW): u8 x s8 pairs summed into a saturating int16",
    "avx2": "AVX2 without VNNI (VPMADDUBSW): u8 x s8 pairs summed into a saturating int16",
    "arm-i8mm": "ARM int8 matrix multiply (SMMLA/UMMLA) and dot product (SDOT): int8 products "
    "summed into int32",
    "arm-dotprod": "ARM dot product (SDOT/UDOT): int8 products summed into int32",
    "none": "no int8 dot-product instructions",
    "unknown": "CPU flags not readable here",
}

#: classes whose u8 x s8 kernels sum pairs into a saturating int16 (7-bit weights avoid it)
SATURATING: FrozenSet[str] = frozenset({"avx512", "avx2"})

X86 = ("x86_64", "amd64", "i386", "i686", "x86")
ARM = ("aarch64", "arm64", "armv8l", "armv8b")


def classify(flags: Iterable[str], machine: Optional[str] = None) -> str:
    """The int8 class of a CPU with these ``/proc/cpuinfo`` flags (x86 ``flags`` or ARM ``Features``).

    ``machine`` (``platform.machine()``) tells x86 from ARM when the flags are ambiguous (empty).
    """
    f = {str(x).strip().lower() for x in flags}
    arch = (machine or "").lower()
    if "amx_int8" in f:
        return "amx"
    if "avx512_vnni" in f:
        return "avx512-vnni"
    if "avx_vnni" in f:
        return "avx-vnni"
    if "avx512bw" in f:
        return "avx512"
    if "avx2" in f:
        return "avx2"
    if "i8mm" in f:
        return "arm-i8mm"
    if "asimddp" in f:
        return "arm-dotprod"
    if f or arch in X86 + ARM:
        return "none"
    return "unknown"


def saturates_u8s8(cls: str) -> bool:
    """Whether the class's u8 x s8 int8 kernels can clip pair sums (``avx2``, ``avx512``; x86
    ``none`` too)."""
    return cls in SATURATING or (cls == "none" and platform.machine().lower() in X86)


def read_cpuinfo(path: str = "/proc/cpuinfo", limit: int = 4 << 20) -> Tuple[str, FrozenSet[str]]:
    """(CPU model name, flags) from the first processor of ``/proc/cpuinfo``; ("", {}) when unreadable."""
    try:
        with open(path, errors="replace") as fh:
            text = fh.read(limit)
    except OSError:
        return "", frozenset()
    model = ""
    flags: FrozenSet[str] = frozenset()
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            if flags and model:
                break  # end of the first processor's block
            continue
        key = key.strip().lower()
        if key in ("flags", "features") and not flags:
            flags = frozenset(value.split())
        elif key in ("model name", "hardware", "cpu model") and not model:
            model = value.strip()
    return model, flags


def _sysctl(*names: str) -> Dict[str, str]:
    """macOS ``sysctl -n`` values (missing names omitted); {} when sysctl cannot run."""
    out: Dict[str, str] = {}
    for name in names:
        try:
            res = subprocess.run(["sysctl", "-n", name], capture_output=True, text=True, timeout=2)
        except (OSError, subprocess.SubprocessError):
            return out
        if res.returncode == 0 and res.stdout.strip():
            out[name] = res.stdout.strip()
    return out


def _darwin() -> Tuple[str, FrozenSet[str]]:
    """macOS: Apple silicon's FEAT_DotProd / FEAT_I8MM, Intel Macs' leaf-7 features, as cpuinfo flags."""
    v = _sysctl(
        "machdep.cpu.brand_string",
        "hw.optional.arm.FEAT_DotProd",
        "hw.optional.arm.FEAT_I8MM",
        "machdep.cpu.leaf7_features",
        "machdep.cpu.features",
    )
    flags = set()
    if v.get("hw.optional.arm.FEAT_DotProd") == "1":
        flags.add("asimddp")
    if v.get("hw.optional.arm.FEAT_I8MM") == "1":
        flags.add("i8mm")
    for word in (v.get("machdep.cpu.leaf7_features", "") + " " + v.get("machdep.cpu.features", "")).split():
        w = word.lower().replace(".", "_")
        flags.add({"avx512vnni": "avx512_vnni", "avxvnni": "avx_vnni"}.get(w, w))
    return v.get("machdep.cpu.brand_string", ""), frozenset(flags)


@lru_cache(maxsize=1)
def cpu_facts() -> Tuple[str, str, FrozenSet[str]]:
    """(CPU model, int8 class, flags) of this machine, read once per process."""
    system = platform.system()
    if system == "Linux":
        model, flags = read_cpuinfo()
    elif system == "Darwin":
        model, flags = _darwin()
    else:  # Windows and others: no flags source without extra packages
        model, flags = "", frozenset()
    machine = platform.machine()
    cls = classify(flags, machine) if flags else "unknown"
    return model or platform.processor() or machine or "unknown CPU", cls, flags


def int8_class() -> str:
    """This machine's int8 instruction class, one of :data:`CLASSES` (see the module docstring)."""
    return cpu_facts()[1]


def isa_info() -> Dict[str, object]:
    """The JSON record of this CPU's int8 path (bench JSON, calibration metadata, autotune cache keys)."""
    model, cls, flags = cpu_facts()
    relevant = sorted(
        f
        for f in flags
        if f
        in ("amx_int8", "amx_tile", "avx512_vnni", "avx_vnni", "avx512bw", "avx2", "asimddp", "i8mm", "ssse3")
    )
    return {
        "cpu": model,
        "int8_class": cls,
        "machine": platform.machine(),
        "flags": relevant,
        "int32_sums": cls not in SATURATING and not saturates_u8s8(cls) and cls != "unknown",
        "description": DESCRIPTIONS[cls],
    }


def isa_line() -> str:
    """One line for reports: ``int8 class: avx2 (AVX2 without VNNI (VPMADDUBSW): ...) on AMD EPYC``."""
    model, cls, _ = cpu_facts()
    return f"int8 class: {cls} ({DESCRIPTIONS[cls]}) on {model}"


def cpu_label() -> str:
    """Short: ``AMD EPYC, int8 class avx2`` (what a measured figure carries)."""
    model, cls, _ = cpu_facts()
    return f"{model}, int8 class {cls}"


def weight_bits(info: Dict[str, object]) -> int:
    """7 when an INT8 file's ``edgeq.info`` says its weights are 7-bit ([-64, 64], ``reduce_range``), else 8
    (edgeq calibrate records ``calibration.reduce_range``; a QAT export names its range in ``weights``)."""
    cal = info.get("calibration")
    if isinstance(cal, dict) and (
        cal.get("reduce_range") is True or "[-64, 64]" in str(cal.get("weights", ""))
    ):
        return 7
    return 7 if "[-64, 64]" in str(info.get("weights", "")) else 8


def saturation_note(
    name: str, info: Dict[str, object], backend: str, cls: Optional[str] = None
) -> Optional[str]:
    """One line when ``backend`` runs an INT8 file whose arithmetic saturates on this CPU class (8-bit
    weights on ``avx2`` / ``avx512``, either activation type: measured on the shipped model, ONNX
    Runtime lost 6 (uint8) and 8 (int8-sym) points of top-1 to it), else None."""
    cls = cls or int8_class()
    if info.get("precision") != "int8-qdq" or cls not in SATURATING or weight_bits(info) != 8:
        return None
    if backend not in ("openvino", "ort-int8"):
        return None
    return (
        f"note: '{name}' has 8-bit weights and this CPU's int8 class is {cls} (no VNNI: u8 x s8 pairs sum "
        f"into a saturating int16), so {backend} computes other Q values here than a VNNI/AMX/ARM CPU; for "
        "the same decisions on every CPU make it again with edgeq calibrate (7-bit weights, its default)"
    )


_noted: set = set()


def note_saturation(path: object, info: Dict[str, object], backend: str) -> Optional[str]:
    """Log :func:`saturation_note` once per file and backend in this process (logger ``edgeq``);
    returns it."""
    import logging
    import os

    text = saturation_note(os.path.basename(str(path)), info, backend)
    key = (os.path.abspath(str(path)), backend)
    if text is not None and key not in _noted:
        _noted.add(key)
        logging.getLogger("edgeq").warning(text)
    return text


__all__ = [
    "CLASSES",
    "DESCRIPTIONS",
    "SATURATING",
    "classify",
    "cpu_facts",
    "cpu_label",
    "int8_class",
    "isa_info",
    "isa_line",
    "note_saturation",
    "read_cpuinfo",
    "saturates_u8s8",
    "saturation_note",
    "weight_bits",
]
