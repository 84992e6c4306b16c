"""The deployment checks (`make deploy-check`): they start real clusters, so `make test` leaves them out."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from deploy.checks.support import Reference


@pytest.fixture(scope="session")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Reference]:
    ref = Reference(tmp_path_factory.mktemp("reference") / "reference.db")
    try:
        yield ref
    finally:
        ref.stop()
