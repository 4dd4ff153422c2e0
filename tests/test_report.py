"""Figures drawn in worker processes (orchestrator.report.figure_workers)."""

from __future__ import annotations

import multiprocessing
import os

import pytest

from orchestrator import report


def figure_text(path, text):
    """A stand-in figure: writes ``text`` and the process that drew it."""
    with report.atomic(path) as f:
        f.write(f"{text} {os.getpid()}")


def figure_dies_in_a_worker(path, text):
    """Kills a worker process that draws it; draws like figure_text in the parent."""
    if multiprocessing.parent_process() is not None:
        os._exit(1)
    figure_text(path, text)


def figure_fails(path, text):
    raise ValueError(f"cannot draw {text}")


def figure_interrupt_handling(path, text):
    """Writes whether Ctrl-C is ignored in the process that draws it."""
    import signal

    with report.atomic(path) as f:
        f.write(f"{text} {signal.getsignal(signal.SIGINT) == signal.SIG_IGN}")


def test_figures_are_drawn_in_the_workers_and_waited_for(tmp_path):
    with report.figure_workers(2):
        for k in range(4):
            report.draw(figure_text, tmp_path / f"f{k}.txt", f"figure {k}")
        report.wait_figures()
        drawn = [(tmp_path / f"f{k}.txt").read_text().split() for k in range(4)]
    assert [d[:2] for d in drawn] == [["figure", str(k)] for k in range(4)]
    assert all(int(d[2]) != os.getpid() for d in drawn)
    assert report._workers is None
    report.draw(figure_text, tmp_path / "here.txt", "here")      # no block open: drawn at once
    assert (tmp_path / "here.txt").read_text() == f"here {os.getpid()}"


def test_the_block_ends_when_its_figures_are_drawn(tmp_path):
    with report.figure_workers(1):
        report.draw(figure_text, tmp_path / "late.txt", "late")
    assert (tmp_path / "late.txt").read_text().startswith("late ")


def test_a_figure_whose_worker_dies_is_drawn_here(tmp_path):
    with report.figure_workers(1):
        report.draw(figure_dies_in_a_worker, tmp_path / "f.txt", "again")
        report.wait_figures()
        report.draw(figure_text, tmp_path / "next.txt", "next")    # the pool is broken now
    assert (tmp_path / "f.txt").read_text() == f"again {os.getpid()}"
    assert (tmp_path / "next.txt").read_text() == f"next {os.getpid()}"


def test_a_figure_that_fails_raises_its_error_and_leaves_no_worker(tmp_path):
    with pytest.raises(ValueError, match="cannot draw this"):
        with report.figure_workers(1):
            report.draw(figure_fails, tmp_path / "f.txt", "this")
    assert report._workers is None and not report._drawing
    assert multiprocessing.active_children() == []


def test_workers_ignore_ctrl_c_from_their_start_and_the_parent_keeps_its_handler(tmp_path):
    """Ctrl-C reaches the workers too (the terminal signals the process group), also while
    they still import: they must survive it and draw."""
    import signal

    before = signal.getsignal(signal.SIGINT)
    with report.figure_workers(1):
        assert signal.getsignal(signal.SIGINT) is before
        for worker in multiprocessing.active_children():     # just started: still importing
            os.kill(worker.pid, signal.SIGINT)
        report.draw(figure_interrupt_handling, tmp_path / "f.txt", "ignored")
        report.draw(figure_text, tmp_path / "g.txt", "drawn")
    assert (tmp_path / "f.txt").read_text() == "ignored True"
    assert int((tmp_path / "g.txt").read_text().split()[1]) != os.getpid()


def test_a_figure_is_not_written_into_a_folder_that_is_gone(tmp_path):
    """A worker still drawing when its run is abandoned (the staging folder discarded) must
    not make that folder again."""
    with pytest.raises(FileNotFoundError):
        with report.atomic(tmp_path / "gone" / "f.png", "wb", make_folder=False) as f:
            f.write(b"png")
    assert not (tmp_path / "gone").exists()


def test_figures_are_drawn_here_where_no_process_can_start(tmp_path, monkeypatch):
    import concurrent.futures

    import multiprocessing.synchronize

    def refuse(self, *args, **kwargs):
        raise OSError(38, "no processes in this sandbox")

    for target in (concurrent.futures.ProcessPoolExecutor, multiprocessing.synchronize.SemLock):
        with monkeypatch.context() as m:      # no process starts; no semaphore can be made
            m.setattr(target, "submit" if target is concurrent.futures.ProcessPoolExecutor else "__init__",
                      refuse)
            with report.figure_workers(2):
                report.draw(figure_text, tmp_path / "f.txt", "here")
        assert (tmp_path / "f.txt").read_text() == f"here {os.getpid()}"
        (tmp_path / "f.txt").unlink()
