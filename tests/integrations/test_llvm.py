"""With MUJOCO_GL=egl (Mesa's libLLVM loaded by dm_control's renderer), a torch optimizer step after
``import npgpe`` segfaulted in triton's import; through the project's SB3 entry point it runs. Real
processes, real torch; skipped where Stable-Baselines3 is not installed (the ``[baselines]`` extra)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from npgpe.integrations import llvm

STEP = ("import torch\np = torch.nn.Parameter(torch.ones(3)); o = torch.optim.Adam([p])\n"
        "(p ** 2).sum().backward(); o.step(); print(f'stepped {float(p.detach().sum()):.3f}')\n")


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MUJOCO_GL": "egl"})


def test_llvm_loaded_reads_the_process_maps(tmp_path):
    maps = tmp_path / "maps"
    maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/x86_64-linux-gnu/libLLVM-15.so.1\n")
    assert llvm.llvm_loaded(maps)
    maps.write_text("7f00-7f01 r-xp 0 08:01 1 /usr/lib/x86_64-linux-gnu/libc.so.6\n")
    assert not llvm.llvm_loaded(maps)
    assert not llvm.llvm_loaded(tmp_path / "absent")


@pytest.mark.heavy
def test_an_sb3_optimizer_runs_after_npgpe_with_mujoco_gl_egl():
    """Without ``keep_triton_out`` both runs end with SIGSEGV on a machine with Mesa and PyPI's torch
    (checked when this test was written: return code −11)."""
    pytest.importorskip("stable_baselines3", reason="Stable-Baselines3 is not installed: pip install -e '.[baselines]'")
    guarded = _run("import npgpe\nimport npgpe.integrations.sb3\n" + STEP)
    assert guarded.returncode == 0 and "stepped 2.997" in guarded.stdout, guarded.stderr[-3000:]
    ppo = _run("import npgpe, gymnasium as gym\nfrom npgpe.integrations.sb3 import RecordingCallback\n"
               "from stable_baselines3 import PPO\n"
               "PPO('MlpPolicy', gym.make('npgpe/Crawler-v0'), n_steps=64, batch_size=32, seed=0).learn(64)\n"
               "print('learned')\n")
    assert ppo.returncode == 0 and "learned" in ppo.stdout, ppo.stderr[-3000:]
