"""The lab's run archive: ``piezo-hil archive`` (the process) and its SQLite index (``piezo-hil runs --dir``).

See ``docs/archive.md``.
"""

from piezo_hil.apps.archive.archiver import Archiver, default_archive_name
from piezo_hil.apps.archive.figures import run_figures, verify_mcap
from piezo_hil.apps.archive.index import INDEX_NAME, ArchiveIndex, check_where, query

__all__ = ["Archiver", "default_archive_name", "run_figures", "verify_mcap", "INDEX_NAME", "ArchiveIndex",
           "check_where", "query"]
