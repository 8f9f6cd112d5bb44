"""What every browser test module shares: the page-errors check."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.browser_support import PageErrors


@pytest.fixture
def errors(request: pytest.FixtureRequest) -> Iterator[PageErrors]:
    """Uncaught page errors and unexpected console errors fail the test; a module's
    ``ALSO_EXPECTED`` names the refusals its tests provoke on purpose."""
    collected = PageErrors(also_expected=getattr(request.module, "ALSO_EXPECTED", ()))
    yield collected
    assert not collected.errors, f"the page reported errors: {collected.errors}"
