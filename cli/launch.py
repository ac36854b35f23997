"""``vidnerf train --nproc N``: the same command run again under torchrun with N processes on this machine."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys

from geometry.errors import InputError


def train_argv(args: argparse.Namespace, flags: tuple[str, ...]) -> list[str]:
    """The ``train`` arguments that parse back to ``args``, without ``--nproc``."""
    argv = ["train"]
    for name in (*flags, "out"):
        if getattr(args, name) is not None:
            argv += [f"--{name.replace('_', '-')}", str(getattr(args, name))]
    argv += [f"--{name}" for name in ("resume", "overwrite", "quiet") if getattr(args, name)]
    return argv + (["--view", "--view-port", str(args.view_port)] if getattr(args, "view", False) else [])


def train_through_torchrun(args: argparse.Namespace, config, flags: tuple[str, ...]) -> None:
    """``train --nproc N``: the same command again under torchrun with N processes on this machine; exits with
    torchrun's status (a signal that stops this process is passed on to torchrun, which passes it to each).
    A new run's settings are checked here first (one line, exit 2, rather than one per process)."""
    if args.nproc < 1:
        raise InputError(f"--nproc must be at least 1, got {args.nproc}")
    if int(os.environ.get("WORLD_SIZE", "1") or "1") > 1:
        raise InputError("--nproc starts torchrun itself; under torchrun leave --nproc out")
    if not args.resume:  # with --resume the run's own settings apply: rank 0 checks them
        config.with_preset_defaults().validate(args.nproc)
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(args.nproc),
               "-m", "cli.main", *train_argv(args, flags)]
    process = subprocess.Popen(command)
    try:
        code = process.wait()
    except KeyboardInterrupt:
        process.send_signal(signal.SIGTERM)
        code = process.wait()
    if code:
        raise SystemExit(code)
