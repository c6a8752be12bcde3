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
