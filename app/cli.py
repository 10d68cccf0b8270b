"""The ``thrifty-study`` command line: one console script, tyro dataclass subcommands.

Each subcommand is a dataclass with a ``run()`` method; heavy imports (torch, robosuite, viser)
happen inside ``run`` so ``--help`` stays fast. User errors (:class:`ThriftyError`) print one
line and exit with status 2, without a traceback.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from thrifty_core.errors import ThriftyError

TaskName = Literal["peg", "stack"]


def _progress_bar(total: int, desc: str, unit: str = "it"):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, file=sys.stderr)


@dataclass
class Demos:
    """Collect successful demonstrations with the scripted supervisor into an HDF5 file."""

    out: Path
    """Output HDF5 file (robomimic-style layout, see docs/DATA.md)."""
    task: TaskName = "peg"
    episodes: int = 30
    """Number of successful demos to keep (failed attempts are counted, not kept)."""
    mode: Literal["keys", "continuous"] = "keys"
    """Supervisor mode: 'keys' acts like a person at the keyboard (one key per step)."""
    seed: int = 100_000
    """Seed of the first episode; attempt i uses seed + i."""
    action_scale: float = 1.0
    """Metres/radians per unit action relative to robosuite's default (the user study used 2)."""
    noise_std: float = 0.0
    """Gaussian noise added to executed motion commands (the user study used 0.02)."""
    force: bool = False
    """Overwrite an existing output file."""

    def run(self) -> int:
        from thrifty_core.demos import write_demos

        if self.out.exists() and not self.force:
            raise ThriftyError(f"{self.out} exists; pass --force to overwrite it")
        if self.out.suffix not in (".hdf5", ".h5"):
            raise ThriftyError(f"output must end in .hdf5 or .h5, got {self.out.name}")
        bar = _progress_bar(self.episodes, f"demos ({self.task}, {self.mode})", "demo")
        attempts = [0]

        def progress(ok: int, tried: int, transitions: int) -> None:
            bar.update(ok - bar.n)
            attempts[0] = tried
            bar.set_postfix(attempts=tried, transitions=transitions)

        try:
            stats = write_demos(
                self.out,
                self.task,
                self.episodes,
                mode=self.mode,
                seed=self.seed,
                task_options={"action_scale": self.action_scale, "noise_std": self.noise_std},
                progress=progress,
            )
        finally:
            bar.close()
        print(
            f"wrote {stats.succeeded} demos ({stats.transitions} transitions, "
            f"{stats.attempted - stats.succeeded} failed attempts) to {self.out}"
        )
        return 0


@dataclass
class ConvertDemos:
    """Convert the paper's 30 human keyboard demos (.npz, robosuite 1.2) to our HDF5 layout."""

    src: Path
    """The paper's file, e.g. ../shared/data/robosuite-30-human-demos.npz."""
    out: Path
    force: bool = False

    def run(self) -> int:
        from thrifty_core.datasets import convert_paper_demos

        if self.out.exists() and not self.force:
            raise ThriftyError(f"{self.out} exists; pass --force to overwrite it")
        ds = convert_paper_demos(self.src, self.out)
        print(f"wrote {len(ds)} demos ({ds.num_transitions} transitions) to {self.out}")
        return 0


Command = Union[
    Annotated[Demos, tyro.conf.subcommand("demos")],
    Annotated[ConvertDemos, tyro.conf.subcommand("convert-demos")],
]


def main(argv: list[str] | None = None) -> int:
    try:
        cmd = tyro.cli(Command, args=argv, prog="thrifty-study")
        return int(cmd.run() or 0)
    except ThriftyError as exc:
        print(f"thrifty-study: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("thrifty-study: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
