"""What the CPU this process runs on can do, for choosing a backend and precision.

Read from the kernel's ``/proc/cpuinfo`` flags (Linux, what the deployment targets run); on a
system without it every feature reads absent, so a choice made from them falls back to the plain
fp32 path rather than guessing. Only the features the choice and the benchmarks name are kept.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .config_dict import DictConfig

CPUINFO = Path("/proc/cpuinfo")
# Strongest first: a benchmark line names those present, in this order.
KNOWN = ("amx_bf16", "amx_int8", "amx_tile", "avx512_bf16", "avx512_fp16", "avx512_vnni",
         "avx_vnni", "avx512f", "avx2")


@dataclass(frozen=True)
class CpuFeatures(DictConfig):
    model: str = "unknown"
    flags: tuple[str, ...] = ()    # the KNOWN flags this CPU has

    @classmethod
    def detect(cls, cpuinfo: Path = CPUINFO) -> "CpuFeatures":
        try:
            text = cpuinfo.read_text()
        except OSError:
            return cls()
        return cls.parse(text)

    @classmethod
    def parse(cls, text: str) -> "CpuFeatures":
        """From the text of ``/proc/cpuinfo`` (the first processor's entry)."""
        model, flags = "unknown", set()
        for line in text.splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name" and model == "unknown":
                model = value.strip()
            elif key == "flags" and not flags:
                flags = set(value.split())
        return cls(model=model, flags=tuple(f for f in KNOWN if f in flags))

    def has(self, flag: str) -> bool:
        return flag in self.flags

    @property
    def native_bf16(self) -> bool:
        """bf16 matrix arithmetic in hardware (AMX tiles or AVX-512 BF16 dot products)."""
        return self.has("amx_bf16") or self.has("avx512_bf16")

    def describe(self) -> str:
        """One short line for benchmark tables: the model and the features that matter here."""
        return f"{self.model} [{' '.join(self.flags) or 'no AVX2'}]"
