"""``thrifty-study bot`` on the command line: :class:`Bot` (tyro reads its fields, those of
:class:`app.bot.BotConfig` plus ``--report``) runs one :class:`app.bot.BrowserBot` session."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from app.bot import BotConfig, BotError, BrowserBot


@dataclass
class Bot(BotConfig):
    """A simulated participant in the real browser: practice, every condition, the TLX (a dry run).

    Start the server with --debug-endpoint (the bot reads the robots' state there). Give
    --experimenter-url and the bot also plays the experimenter (starts each next part)."""

    report: Path | None = None
    """Write what the bot saw and did here (JSON; a new file ending in .json)."""
    overwrite: bool = False
    """Replace an existing --report file."""

    def config(self) -> BotConfig:
        return BotConfig(**{f.name: getattr(self, f.name) for f in fields(BotConfig)})

    def run(self) -> int:
        cfg = self.config()
        cfg.validate()
        if self.report is not None:  # checked before the browser starts; missing folders are made
            from thrifty_core.outpaths import check_output_file

            check_output_file(self.report, flag="--report", overwrite=self.overwrite, suffixes=(".json",))
        bot = BrowserBot(cfg)
        try:
            bot.open()
            rep = bot.run()
        except BotError:
            if self.report is not None:
                bot.report.write(self.report)
            raise
        finally:
            bot.close()
        if self.report is not None:
            rep.write(self.report)
        print(
            f"bot: {'finished' if rep.finished else 'stopped'} after {rep.seconds:.0f} s: "
            f"{len(rep.parts)} parts, {len(rep.presses)} key presses ({rep.presses_acknowledged} stepped), "
            f"{rep.requests_seen} requests, {rep.takeovers} take-overs, {rep.flips} card flips, "
            f"{rep.tlx_submitted} TLX form(s), {len(rep.outages)} outage(s), {len(rep.errors)} page error(s)"
        )
        return 0 if rep.finished else 1


__all__ = ["Bot"]
