"""edge_app.machine: the CPU line every benchmark prints and stores, read from cpuinfo."""
from edge_app.machine import format_machine, machine_info

X86 = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz
flags\t\t: fpu sse2 avx avx2 fma avx512f avx512_vnni
processor\t: 1
model name\t: Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz
flags\t\t: fpu sse2 avx avx2 fma avx512f avx512_vnni
"""
AVX2_ONLY = "model name\t: AMD EPYC\nflags\t\t: fpu sse2 avx avx2 fma\n"
ARM = "processor\t: 0\nFeatures\t: fp asimd evtstrm aes crc32 asimddp\nCPU implementer\t: 0x41\n"


def test_reads_the_cpu_and_the_extensions_that_decide_kernel_speed(tmp_path):
    cases = ((X86, "Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz", ["avx2", "fma", "avx512f", "avx512_vnni"], True),
             (AVX2_ONLY, "AMD EPYC", ["avx2", "fma"], False),
             (ARM, None, ["asimd", "asimddp"], True))
    for text, cpu, isa, dot in cases:
        p = tmp_path / "cpuinfo"
        p.write_text(text)
        info = machine_info(p)
        assert info["isa"] == isa and info["int8_dot_product"] is dot
        if cpu:
            assert info["cpu"] == cpu
        line = format_machine(info)
        assert line.startswith("machine: ") and ("yes" if dot else "no") in line


def test_a_machine_without_cpuinfo_still_reports(tmp_path):
    info = machine_info(tmp_path / "absent")
    assert info["isa"] == [] and info["int8_dot_product"] is False and info["cores"] >= 1 and info["cpu"]
    assert "no listed ISA extensions" in format_machine(info)
