"""Running the app: ``datagen serve-annotation`` calls :func:`serve` (entry point ``datagen.apps:annotation``)."""

from __future__ import annotations

import logging
from pathlib import Path


def serve(workspace: Path | str, tasks_dir: Path | str, host: str = "127.0.0.1", port: int = 8080,
          overrides: list[str] | None = None) -> None:
    """Serve the study on ``host:port`` until interrupted (one process: the state lives in it)."""
    import uvicorn

    from annotation_ui.app import create_app

    logging.basicConfig(level=logging.INFO, format="%(levelname)s: %(message)s")
    app = create_app(workspace, tasks_dir, overrides=overrides)
    uvicorn.run(app, host=host, port=port, log_level="warning", access_log=False, server_header=False,
                date_header=True, timeout_graceful_shutdown=5)
