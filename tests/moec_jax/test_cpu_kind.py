"""infra.io.cpu_kind reads what sets XLA's CPU code from cpuinfo; arms.machine_kind prints it per run."""
from experiments.analysis.arms import machine_kind
from moec_jax.infra.io import cpu_kind

ZEN = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 23
model\t\t: 49
model name\t: AMD EPYC
flags\t\t: fpu sse4_2 avx avx2 fma sha_ni

processor\t: 1
cpu family\t: 25
flags\t\t: avx512f
"""


def test_cpu_kind_reads_the_first_processor_by_hand():
    assert cpu_kind(ZEN) == {"family": 23, "model": 49, "simd": ["avx", "avx2", "fma", "sse4_2"]}
    assert cpu_kind("model name : x\nflags : avx512f avx2\n") == {"family": None, "model": None, "simd": ["avx2", "avx512f"]}
    assert set(cpu_kind()) <= {"family", "model", "simd"}  # this machine's, whatever it is


def test_machine_kind_names_the_cpu_or_says_it_was_not_recorded():
    kind = {"family": 23, "model": 49, "simd": ["avx", "avx2"]}
    assert machine_kind({"meta": {"processor": "AMD EPYC", "cpu_kind": kind}}) == "AMD EPYC (family 23 model 49, avx/avx2)"
    assert machine_kind({"meta": {"processor": "AMD EPYC"}}) == "AMD EPYC (cpu kind not recorded)"
