import io

from arpctl.util.progress import Progress


def test_non_terminal_gets_whole_lines_not_redraws():
    stream = io.StringIO()
    with Progress(100, "train", unit="step", stream=stream, log_every=3600) as bar:
        bar.n = 40  # a resumed run
        for _ in range(60):
            bar.update(1, loss=0.123456)
        bar.set(epoch=2)
        bar.refresh(running="a/seed-0:policy 3")
    text = stream.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert len(lines) == 2  # when it started, and where it ended: nothing in between within log_every
    assert lines[-1].startswith("train: 100%") and "100/100" in lines[-1]
    assert "loss=0.1235 epoch=2 running=a/seed-0:policy 3" in lines[-1]


def test_disabled_writes_nothing():
    stream = io.StringIO()
    with Progress(None, "convert", stream=stream, enabled=False) as bar:
        bar.update(1, frames=3)
        bar.refresh()
    assert stream.getvalue() == ""


def test_rate_and_eta_are_the_whole_runs_when_work_finishes_rarely(monkeypatch):
    """An ablation finishes a cell every ~16 minutes and redraws every 10 s in between: the rate and
    the ETA must be the run's average, not an average over redraws (that read 10 s/cell and a 1:43 ETA)."""
    import re

    clock = [0.0]
    monkeypatch.setattr("tqdm.std.time", lambda: clock[0])
    stream = io.StringIO()
    with Progress(12, "ablation cells", unit="cell", stream=stream, log_every=10) as bar:
        for tick in range(1, 200):
            clock[0] = 10.0 * tick
            bar.update(1) if tick in (96, 192) else bar.refresh(running="none/seed-0")
        last = stream.getvalue().splitlines()[-1]
    seconds_per_cell = float(re.search(r"([\d.]+)s/cell", last).group(1))
    assert 900 < seconds_per_cell < 1000, last  # 1990 s for 2 cells
    assert "<2:46:" in last or "<2:45:" in last, last  # 10 cells left at ~995 s each


def test_a_bar_open_elsewhere_does_not_put_escapes_in_a_log():
    """tqdm gives a bar opened while another is open a lower row and moves the cursor there: in a
    log of whole lines that came out as `\\x1b[A` and blank lines (it made this file's tests flaky
    when another test in the same worker left a bar open)."""
    from tqdm import tqdm

    other = tqdm(total=5, file=io.StringIO())
    try:
        stream = io.StringIO()
        with Progress(10, "train", stream=stream) as bar:
            bar.update(10)
        text = stream.getvalue()
        assert "\x1b" not in text, repr(text)
        assert text.splitlines()[-1].startswith("train: 100%"), repr(text)
    finally:
        other.close()
