"""Fixtures shared by the test modules."""

from __future__ import annotations

import pytest

from pblfusion.body import BodyModel


@pytest.fixture(scope="module")
def body():
    """The bundled body model, loaded once per test module (module scope, not session: a test may move
    a fit's model, and with it the body's buffers, to float64)."""
    return BodyModel.load()
