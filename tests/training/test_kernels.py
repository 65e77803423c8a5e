"""npgpe._kernels: the AVX2 kernels pinned before NumPy loads, only where that can hold for the whole process."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

from npgpe import _kernels

ROOT = Path(__file__).resolve().parents[2]
WANTED = _kernels.pinned_environment(metadata.version("numpy"))


def test_pins_each_variable_the_user_has_not_set():
    environ = {"NPY_DISABLE_CPU_FEATURES": WANTED["NPY_DISABLE_CPU_FEATURES"]}
    assert _kernels.pin(environ, numpy_loaded=False, avx2=True) == "avx2"
    assert environ == WANTED
    # a value of the user's own is kept, and the state says the kernels are not the pinned ones
    environ = {"OPENBLAS_CORETYPE": "SkylakeX"}
    state = _kernels.pin(environ, numpy_loaded=False, avx2=True)
    assert environ["OPENBLAS_CORETYPE"] == "SkylakeX" and state.startswith("native") and "OPENBLAS_CORETYPE" in state


@pytest.mark.parametrize("environ, numpy_loaded, avx2, why", [
    ({"NPGPE_NATIVE_KERNELS": "1"}, False, True, "NPGPE_NATIVE_KERNELS"),
    ({}, True, True, "numpy was imported before npgpe"),
    ({}, False, False, "no AVX2"),
])
def test_leaves_the_environment_alone_where_the_pin_cannot_hold(environ, numpy_loaded, avx2, why):
    before = dict(environ)
    assert _kernels.pin(environ, numpy_loaded=numpy_loaded, avx2=avx2) == f"native ({why})"
    assert environ == before  # children of this process load what it loaded


def test_a_process_started_pinned_counts_as_pinned_whatever_it_imported_first():
    assert _kernels.pin(dict(WANTED), numpy_loaded=True, avx2=False) == "avx2"


def test_the_numpy_feature_names_follow_its_release():
    assert _kernels.pinned_environment("2.4.6")["NPY_DISABLE_CPU_FEATURES"].split()[0] == "X86_V4"
    assert "AVX512F" in _kernels.pinned_environment("2.3.5")["NPY_DISABLE_CPU_FEATURES"].split()


def test_reads_avx2_and_fma_from_the_cpu_flags(tmp_path):
    if not (sys.platform == "linux" and _kernels.platform.machine() in ("x86_64", "AMD64")):
        pytest.skip("reads /proc/cpuinfo of x86-64 Linux")
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma\n")
    assert _kernels.cpu_has_avx2(str(cpuinfo))
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx\n")
    assert not _kernels.cpu_has_avx2(str(cpuinfo))
    assert not _kernels.cpu_has_avx2(str(tmp_path / "absent"))


def _loaded(code: str, env=None) -> dict:
    probe = ("import json, threadpoolctl; from numpy._core._multiarray_umath import __cpu_features__ as f; "
             "import npgpe; print(json.dumps({'state': npgpe._kernels.state(), 'x86_v4': f.get('X86_V4', False), "
             "'openblas': [i.get('architecture') for i in threadpoolctl.threadpool_info() "
             "if i['internal_api'] == 'openblas']}))")
    done = subprocess.run([sys.executable, "-c", code + probe], cwd=ROOT, capture_output=True, text=True, env=env,
                          timeout=300, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not _kernels.cpu_has_avx2(), reason="pins only on x86-64 Linux with AVX2")
def test_importing_npgpe_first_loads_the_avx2_kernels_and_numpy_first_the_cpus_own():
    import os
    clean = {k: v for k, v in os.environ.items() if k not in WANTED and k != _kernels.OPT_OUT}
    pinned = _loaded("import npgpe; ", env=clean)
    assert pinned["state"] == "avx2" and not pinned["x86_v4"] and set(pinned["openblas"]) == {"Haswell"}
    native = _loaded("import numpy; ", env=clean)
    assert native["state"] == "native (numpy was imported before npgpe)"
    assert "Haswell" not in native["openblas"] or not _has_avx512()  # a CPU with AVX-512 picks its own kernels
    # a child of a pinned process is pinned, whatever it imports first
    inherited = _loaded("import numpy; ", env=clean | WANTED)
    assert inherited == pinned


def _has_avx512() -> bool:
    with open("/proc/cpuinfo", encoding="ascii", errors="replace") as file:
        return any(line.startswith("flags") and "avx512f" in line.split() for line in file)
