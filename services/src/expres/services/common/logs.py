"""Structured JSON logging with the current request id on every line.

Records are formatted and written on a listener thread (`logging.handlers.QueueHandler`): the event loop
only enqueues them, so a slow or full stderr pipe never stalls request handling, and the JSON encoding
of the access line (a measurable share of a small request) leaves the request path. Lines still queued when the process is killed with SIGKILL are lost; a normal exit
flushes them.
"""

from __future__ import annotations

import atexit
import copy
import json
import logging
import logging.handlers
import queue
import sys
from contextvars import ContextVar
from datetime import datetime, timezone
from typing import Any, TextIO

_request_id: ContextVar[str | None] = ContextVar("expres_request_id", default=None)

# Attributes every LogRecord has; anything else was passed through `extra=` and belongs in the line.
# `request_id` is written by the formatter itself (the queue handler attaches it to every record).
_STANDARD_ATTRIBUTES = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {
    "message",
    "asctime",
    "request_id",
}


def current_request_id() -> str | None:
    return _request_id.get()


def set_request_id(request_id: str | None) -> object:
    """Sets the id for the current context; returns a token for `reset_request_id`."""
    return _request_id.set(request_id)


def reset_request_id(token: object) -> None:
    _request_id.reset(token)  # type: ignore[arg-type]


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message, service, request_id and any extras."""

    def __init__(self, service: str) -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        line: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, tz=timezone.utc).isoformat(
                timespec="milliseconds"
            ),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "service": self.service,
        }
        request_id = getattr(record, "request_id", None) or current_request_id()
        if request_id is not None:
            line["request_id"] = request_id
        for key, value in vars(record).items():
            if key not in _STANDARD_ATTRIBUTES and not key.startswith("_"):
                line[key] = value
        if record.exc_info:
            line["exception"] = self.formatException(record.exc_info)
        elif record.exc_text:  # formatted before the record crossed to the listener thread
            line["exception"] = record.exc_text
        return json.dumps(line, default=str)


class _ContextQueueHandler(logging.handlers.QueueHandler):
    """Enqueues a copy of the record with what only this thread knows resolved: the message, the request
    id (a context variable) and the traceback text; the JSON line is made on the listener thread."""

    def prepare(self, record: logging.LogRecord) -> logging.LogRecord:
        prepared = copy.copy(record)
        prepared.msg, prepared.args = record.getMessage(), None
        if record.exc_info:
            prepared.exc_text = logging.Formatter().formatException(record.exc_info)
            prepared.exc_info = None
        if getattr(record, "request_id", None) is None:
            prepared.request_id = current_request_id()
        return prepared


_listener: logging.handlers.QueueListener | None = None


def stop_logging() -> None:
    """Writes out every queued line and stops the listener thread (also run at exit)."""
    global _listener
    if _listener is not None:
        _listener.stop()
        _listener = None


def configure_logging(service: str, level: str = "INFO", stream: TextIO | None = None) -> None:
    """Routes the root logger (uvicorn's included) to `stream` (stderr) as JSON lines, written by a
    listener thread; idempotent."""
    global _listener
    stop_logging()
    writer = logging.StreamHandler(stream or sys.stderr)
    writer.setFormatter(JsonFormatter(service))
    records: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    _listener = logging.handlers.QueueListener(records, writer)
    _listener.start()
    root = logging.getLogger()
    root.handlers = [_ContextQueueHandler(records)]
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error"):
        logging.getLogger(name).handlers = []
        logging.getLogger(name).propagate = True
    # The access middleware logs each request with its id and duration; uvicorn's line would repeat it.
    logging.getLogger("uvicorn.access").disabled = True


atexit.register(stop_logging)
