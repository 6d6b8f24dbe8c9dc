"""One BLAS thread inside the pipeline's runs (vorslam.threads)."""

from __future__ import annotations

import numpy as np  # noqa: F401 - loads BLAS before the limit, as a user's script would
import pytest
from threadpoolctl import threadpool_info

from vorslam.threads import BLAS_THREAD_VARIABLES, single_threaded_blas


def _blas_threads() -> list[int]:
    return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]


@pytest.fixture
def no_thread_variables(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in BLAS_THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)


def test_blas_has_one_thread_inside_and_its_own_count_after(no_thread_variables: None) -> None:
    before = _blas_threads()
    if not before:
        pytest.skip("threadpoolctl finds no BLAS in this numpy")
    with single_threaded_blas():
        assert _blas_threads() == [1] * len(before)
    assert _blas_threads() == before


def test_a_thread_count_the_user_set_is_obeyed(monkeypatch: pytest.MonkeyPatch) -> None:
    before = _blas_threads()
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    with single_threaded_blas():
        assert _blas_threads() == before


def test_run_log_limits_blas(no_thread_variables: None, tmp_path, monkeypatch) -> None:
    """The limit is on for the whole of a run made through the Python API."""
    import vorslam.runner as runner

    seen: list[list[int]] = []

    def fake_make_slam(*args, **kwargs):
        seen.append(_blas_threads())
        raise RuntimeError("stop here")

    monkeypatch.setattr(runner, "make_slam", fake_make_slam)
    log = tmp_path / "one.clf"
    log.write_text("FLASER 3 1.0 1.0 1.0 0 0 0 0 0 0 1.0 host 1.0\n")
    from vorslam.config import Config

    with pytest.raises(RuntimeError, match="stop here"):
        runner.run_log(log, tmp_path / "out", Config())
    if _blas_threads():
        assert seen == [[1] * len(_blas_threads())]
