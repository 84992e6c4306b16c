"""A worker's evaluators: one per run config, built from the config its master serves, fetched once.

A job names its run and its config's digest; the cache asks that run's master for the config
(demewalk/<run>/config/<digest>), checks the digest, builds an evaluator from it with the
process's factory, and keeps the few most recently used. A config that cannot be fetched is
ConfigUnavailableError (the job is left to be issued again); one that fails to decode or to build
an evaluator is BadConfigError (the job fails, and the config is not tried again for a minute).
An evaluator with a share_prewalks(share) method (TrialRunner) is given the run's shared pre-walks
(worker/shared_prewalks.py), and one with precompute(seeds) computes the pre-walks a master hands
an idle worker; snapshots that came with jobs are stocked with the share of their config.
"""

from __future__ import annotations

import collections
import importlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from demewalk.common import keys, wire
from demewalk.common.config import RunConfig
from demewalk.common.messages import EvalJob, EvalResult
from demewalk.common.protocol import ConfigReply, PrewalkSnapshot
from demewalk.common.wire import WireError
from demewalk.worker.shared_prewalks import SharedPrewalks

log = logging.getLogger(__name__)

EvaluateFn = Callable[[EvalJob, str], EvalResult]
#: cfg -> an object with evaluate(job, worker) (and maybe close()), or a callable (job, worker).
EvaluatorFactory = Callable[[RunConfig], Any]

#: Config fetch: attempts and per-attempt timeout (s).
CONFIG_ATTEMPTS = 4
CONFIG_TIMEOUT_S = 5.0


def resolve_factory(spec: str | EvaluatorFactory) -> EvaluatorFactory:
    """A factory from "package.module:function" (importable by a fresh process), or itself."""
    if not isinstance(spec, str):
        return spec
    mod, sep, attr = spec.partition(":")
    if not sep or not mod or not attr:
        raise ValueError(f"evaluator factory {spec!r} is not of the form 'package.module:function'")
    fn = getattr(importlib.import_module(mod), attr)
    if not callable(fn):
        raise ValueError(f"evaluator factory {spec!r} is not callable")
    return fn


class BadConfigError(Exception):
    """A config (or evaluator) this worker cannot build: the jobs that need it fail."""


class ConfigUnavailableError(Exception):
    """The config could not be fetched (no master answered)."""


class EvaluatorCache:
    """digest -> evaluator built from that run's config, fetched once; least recently used evicted."""

    def __init__(self, session: zenoh.Session, factory: EvaluatorFactory, size: int, stop: threading.Event,
                 worker_id: str = "") -> None:
        self.session, self.factory, self.size, self.stop = session, factory, max(1, size), stop
        self.worker_id = worker_id
        self._cache: collections.OrderedDict[str, tuple[EvaluateFn, Callable[[], Any] | None, Any]] = (
            collections.OrderedDict()
        )
        self._bad: dict[str, tuple[float, str]] = {}  # digest -> (retry after, error)
        self._shares: dict[str, SharedPrewalks] = {}  # digest -> its evaluator's share

    def get(self, run_id: str, digest: str) -> EvaluateFn:
        """The evaluate function for run_id's config of this digest, built on first use.

        BadConfigError if the config or its evaluator cannot be built (remembered for a minute),
        ConfigUnavailableError if no master served the config.
        """
        hit = self._cache.get(digest)
        if hit is not None:
            self._cache.move_to_end(digest)
            return hit[0]
        bad = self._bad.get(digest)
        if bad is not None and time.monotonic() < bad[0]:
            raise BadConfigError(bad[1])
        try:
            cfg = self._fetch(run_id, digest)
            obj = self.factory(cfg)
        except BadConfigError as err:
            self._bad[digest] = (time.monotonic() + 60.0, str(err))
            raise
        except ConfigUnavailableError:
            raise
        except Exception as err:
            msg = f"evaluator for config {digest[:12]} failed to build: {type(err).__name__}: {err}"
            self._bad[digest] = (time.monotonic() + 60.0, msg)
            raise BadConfigError(msg) from err
        fn = obj.evaluate if hasattr(obj, "evaluate") else obj
        closer = getattr(obj, "close", None)
        attach = getattr(obj, "share_prewalks", None)
        if callable(attach) and self.worker_id:
            self._shares[digest] = SharedPrewalks(self.session, run_id, self.worker_id, self.stop)
            attach(self._shares[digest])
        self._cache[digest] = (fn, closer if callable(closer) else None, obj)
        while len(self._cache) > self.size:
            old, (_, old_close, _) = self._cache.popitem(last=False)
            self._shares.pop(old, None)
            if old_close is not None:
                old_close()
        log.info("built an evaluator for config %s of run %s", digest[:12], run_id)
        return fn

    def _fetch(self, run_id: str, digest: str) -> RunConfig:
        delay = 0.5
        for attempt in range(CONFIG_ATTEMPTS):
            for r in self.session.get(keys.config(run_id, digest), timeout=CONFIG_TIMEOUT_S):
                if r.ok is None:
                    continue
                try:
                    reply = wire.decode(r.ok.payload, ConfigReply)
                    if reply.digest != digest:
                        raise ValueError(f"asked for config {digest[:12]}, got {reply.digest[:12]}")
                    return reply.config()
                except (WireError, ValueError) as err:
                    raise BadConfigError(f"config {digest[:12]} of run {run_id}: {err}") from err
            if attempt + 1 < CONFIG_ATTEMPTS and self.stop.wait(delay):
                break
            delay *= 2
        raise ConfigUnavailableError(f"no master answered for config {digest[:12]} of run {run_id}")

    def shares(self, run_id: str) -> bool:
        """Whether an evaluator built here for this run takes shared pre-walks (then its jobs may
        come with their snapshots)."""
        return any(sh.run_id == run_id for sh in self._shares.values())

    def stock(self, snaps: Sequence[PrewalkSnapshot]) -> None:
        """Hand snapshots that came with jobs to the share of their config (none: they are let go)."""
        for snap in snaps:
            share = self._shares.get(snap.config_digest)
            if share is not None:
                share.stock(snap)

    def precompute(self, run_id: str, digest: str, seeds: tuple[int, ...]) -> bool:
        """Compute and offer these pre-walks with the evaluator of this config; False when it has none
        (or the config cannot be had: a hint is only a hint, nothing waits on it)."""
        try:
            self.get(run_id, digest)
        except (BadConfigError, ConfigUnavailableError) as err:
            log.info("skipped pre-walks %s: %s", seeds, err)
            return False
        obj = self._cache[digest][2]
        fn = getattr(obj, "precompute", None)
        if not callable(fn):
            return False
        fn(seeds)
        return True

    def close(self) -> None:
        for _, closer, _ in self._cache.values():
            if closer is not None:
                try:
                    closer()
                except Exception:
                    log.exception("closing an evaluator failed")
        self._cache.clear()
        self._shares.clear()
