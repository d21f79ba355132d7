"""Shared fixtures: run configs built from the shipped profiles, and a cache of finished runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import settings

from cdprctl.cli.app import main
from cdprctl.runner import experiment
from cdprctl.settings import config

# CI replays a fixed set of fuzzed inputs (a landing must not depend on luck);
# local runs keep exploring new ones.
settings.register_profile("ci", derandomize=True, database=None)
if os.environ.get("CI"):
    settings.load_profile("ci")


def ideal(cfg: config.RunConfig) -> config.RunConfig:
    """A copy of the run config with measurement noise and winch lag switched off."""
    return cfg.with_adapter_settings(
        "sim", {"noise": {"center_px": 0.0, "translation_rel": 0.0, "rotation_deg": 0.0}, "lag": False}
    )


@pytest.fixture(scope="session")
def run_cache(tmp_path_factory):
    """``run(controller, perturbation, seed=0, ideal=False)`` → RunOutcome, each computed once per session."""
    cache: dict[tuple, experiment.RunOutcome] = {}
    root: Path = tmp_path_factory.mktemp("runs")

    def run(controller: str, perturbation: str = "none", seed: int = 0, ideal_sim: bool = False):
        key = (controller, perturbation, seed, ideal_sim)
        if key not in cache:
            cfg = config.build(controller=controller, perturbation=perturbation, seed=seed)
            if ideal_sim:
                cfg = ideal(cfg)
            out = root / "-".join(str(k) for k in key)
            cache[key] = experiment.run_experiment(cfg, out)
        return cache[key]

    return run


@pytest.fixture
def cli(capsys, monkeypatch):
    """``cli(*args)`` runs cdprctl's ``main(args)`` in-process → (exit code, stdout, stderr)."""
    monkeypatch.delenv("CDPRCTL_DEBUG", raising=False)

    def run(*args) -> tuple[int, str, str]:
        capsys.readouterr()
        with pytest.raises(SystemExit) as info:
            main([str(a) for a in args])
        out, err = capsys.readouterr()
        code = info.value.code
        return (0 if code is None else code), out, err

    return run


def interrupt_run(args: list[str], out_dir: Path, after_s: float, sig: int = signal.SIGINT) -> tuple[int, str]:
    """Start ``cdprctl run ARGS --out OUT_DIR`` as a real process, send ``sig`` ``after_s`` after its
    config.yaml appears, and return (exit code, stderr)."""
    env = {k: v for k, v in os.environ.items() if k != "CDPRCTL_DEBUG"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cdprctl", "run", *args, "--out", str(out_dir)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        # a runner started in the background may ignore SIGINT; the child must not
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 30
        while not (out_dir / "config.yaml").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        time.sleep(after_s)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, err
