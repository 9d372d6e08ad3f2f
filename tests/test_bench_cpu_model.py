"""benchmarks.cpu_model: every figure names its CPU by model, family / model and the vector
units that set its peak, so the two kinds our sessions alternate between stay apart even
where a virtual machine hides the marketing name."""

import benchmarks

AMD = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 25
model\t\t: 17
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_bf16 avx512_vnni

processor\t: 1
vendor_id\t: AuthenticAMD
cpu family\t: 99
model\t\t: 1
model name\t: not the first processor
flags\t\t: fpu
"""

INTEL = """processor : 0
cpu family : 6
model : 143
model name : Intel(R) Xeon(R) Processor
flags : fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile
"""


def test_names_model_family_and_vector_units_of_the_first_processor():
    assert (
        benchmarks.cpu_model(AMD) == "AMD EPYC (family 25 model 17; AVX-512, AVX512_BF16, no AMX)"
    )
    assert (
        benchmarks.cpu_model(INTEL)
        == "Intel(R) Xeon(R) Processor (family 6 model 143; AVX-512, AVX512_BF16, AMX)"
    )


def test_without_flags_or_family_it_keeps_what_it_has():
    assert benchmarks.cpu_model("model name : Some CPU\n") == "Some CPU"
    assert benchmarks.cpu_model("model name : X\nflags : avx2\n") == (
        "X (no AVX-512, no AVX512_BF16, no AMX)"
    )
    assert benchmarks.cpu_model("") != ""  # the platform's string, or 'unknown'


def test_machine_info_carries_it():
    assert benchmarks.machine_info()["cpu"] == benchmarks.cpu_model()
