"""study: the user-study layer: config, protocol, SQLite store, TLX, export, report.

Imports ``thrifty_core`` only (never viser or ``app``). Entry points for the CLI are in
:mod:`study.api`.
"""

from study.config import StudyConfig, load_config
from study.errors import (
    ConfigError,
    ExportError,
    ProtocolError,
    StoreError,
    StudyError,
    TLXError,
)
from study.export import export_study
from study.protocol import Step, Study
from study.report import write_report
from study.store import StudyStore

__all__ = [
    "ConfigError",
    "ExportError",
    "ProtocolError",
    "Step",
    "StoreError",
    "Study",
    "StudyConfig",
    "StudyError",
    "StudyStore",
    "TLXError",
    "export_study",
    "load_config",
    "write_report",
]
