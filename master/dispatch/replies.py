"""Ending a Zenoh query: a get ends only when its Query is dropped (zenoh.md (b)), never leave one to the collector."""

from __future__ import annotations

import contextlib
import logging

import zenoh

log = logging.getLogger(__name__)


def drop(query: zenoh.Query) -> None:
    """End the query's get now (no reply, or after its replies)."""
    with contextlib.suppress(Exception):  # already dropped, or the session is closed
        query.drop()


def reply_err(query: zenoh.Query, text: str) -> None:
    """Answer the query with the error "demewalk: text" and end its get."""
    try:
        query.reply_err(f"demewalk: {text}".encode())
    except Exception as err:
        log.debug("error reply failed: %s", err)
    drop(query)
