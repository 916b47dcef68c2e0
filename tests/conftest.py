"""Shared test fixtures. The tests run in 64-bit floats, as the CLI, the notebooks and the scripts do
(``spatialzoo.enable_x64`` before any JAX array exists)."""

import pytest

import spatialzoo

spatialzoo.enable_x64()


@pytest.fixture
def interrupt_progress(monkeypatch):
    """``interrupt_progress(at)``: the ``at``-th update of any tqdm progress bar raises KeyboardInterrupt (the
    samplers' and filters' bars advance once per block or step), as a user's Ctrl-C there would."""
    from tqdm.auto import tqdm

    original = tqdm.update

    def arm(at: int) -> None:
        calls = {"n": 0}

        def interrupting_update(self, k=1):
            calls["n"] += 1
            if calls["n"] == at:
                raise KeyboardInterrupt
            return original(self, k)

        monkeypatch.setattr(tqdm, "update", interrupting_update)

    return arm
