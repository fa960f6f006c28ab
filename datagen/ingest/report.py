"""What an ingest returns (IngestReport), the file-level failure (IngestFormatError), and the
collector of per-row problems that become ``errors`` rows."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import psutil

from schemas import ErrorRow

# A report holds at most this many ErrorRow objects; the errors table holds all of them.
REPORT_ERROR_CAP = 10_000


class IngestFormatError(ValueError):
    """The annotation file is truncated, not JSON, or not the expected format. Nothing was written."""


@dataclass
class IngestReport:
    """Outcome of one ingest transaction.

    ``batch`` is None when nothing new was found (a re-ingest), in which case nothing was committed.
    ``errors`` lists the skipped rows (capped at REPORT_ERROR_CAP; ``rows_skipped`` counts all of them).
    ``peak_rss_mb`` is the peak resident memory of this process sampled during the ingest.
    ``images_in_file`` / ``annotations_in_file`` count the file's records, good or bad;
    ``images_resolved`` / ``annotations_resolved`` those of them now in the workspace (added by this
    ingest or already there), so an ingest that took nothing of a non-empty file shows as such.
    ``warnings``: what the file does oddly without a row being skipped (two of its categories with one
    name, merged into one category).
    """

    batch: str | None
    source: str
    file: str
    images_added: int = 0
    image_sources_added: int = 0
    annotations_added: int = 0
    annotations_linked: int = 0
    categories_added: int = 0
    rows_skipped: int = 0
    errors: list[ErrorRow] = field(default_factory=list)
    seconds: float = 0.0
    peak_rss_mb: float = 0.0
    images_in_file: int = 0
    annotations_in_file: int = 0
    images_resolved: int = 0
    annotations_resolved: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def committed(self) -> bool:
        return self.batch is not None

    def summary(self) -> str:
        state = f"batch {self.batch}" if self.batch else "nothing new, no batch committed"
        return (
            f"{self.file} ({self.source}): {state}; {self.images_added} images, "
            f"{self.image_sources_added} image sources, {self.annotations_added} annotations "
            f"({self.annotations_linked} linked), {self.categories_added} categories, "
            f"{self.rows_skipped} rows skipped; {self.seconds:.1f} s, peak RSS {self.peak_rss_mb:.0f} MB"
        )


class RssMonitor:
    """Samples this process's RSS in a background thread; ``peak_mb`` is the maximum seen."""

    def __init__(self, interval_s: float = 0.05):
        self._proc = psutil.Process()
        self._interval = interval_s
        self._peak = self._proc.memory_info().rss
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ingest-rss", daemon=True)
        self.started = time.perf_counter()

    def _run(self) -> None:
        while not self._stop.wait(self._interval):
            self._peak = max(self._peak, self._proc.memory_info().rss)

    def __enter__(self) -> RssMonitor:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self._peak = max(self._peak, self._proc.memory_info().rss)

    @property
    def peak_mb(self) -> float:
        return self._peak / 2**20

    @property
    def seconds(self) -> float:
        return time.perf_counter() - self.started
