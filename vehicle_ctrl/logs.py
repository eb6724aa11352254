"""Structured logs: one JSON object per line on stderr (journald keeps them), written off the hot path.

The loop only puts records on a queue (logging.handlers.QueueHandler); a
listener thread formats and writes them.
"""

from __future__ import annotations

import json
import logging
import logging.handlers
import queue
import sys


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        body = {
            "ts": round(record.created, 6),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        body.update(getattr(record, "fields", {}))
        if record.exc_info:
            body["exc"] = self.formatException(record.exc_info)
        return json.dumps(body, default=str)


def setup(level: int = logging.INFO, stream=None) -> logging.handlers.QueueListener:
    """Route all logging through a queue to a JSON stream handler; returns the started listener."""
    q: queue.SimpleQueue = queue.SimpleQueue()
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter())
    listener = logging.handlers.QueueListener(q, handler, respect_handler_level=False)
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(q)]
    root.setLevel(level)
    listener.start()
    return listener


def event(logger: logging.Logger, msg: str, level: int = logging.INFO, **fields) -> None:
    logger.log(level, msg, extra={"fields": fields})
