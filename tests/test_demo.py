"""`arpctl demo` at a toy budget: the README's first command runs end to end and prints the table."""

from arpctl.cli import main


def test_demo_prints_the_core_table_and_draws_its_pictures(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--seeds", "1", "--episodes", "2", "--image-size", "32",
            "--tokenizer-epochs", "1", "--policy-epochs", "1", "--eval-every", "1", "--eval-episodes", "1",
            "--no-progress"]
    assert main(args) == 0
    table = capsys.readouterr().out
    for label in ("Neither", "+ Align", "+ IRH", "ARP (Ours)"):
        assert label in table
    assert "button-press-topdown-v3" in table and "—" not in table  # every cell finished
    # n, and the test against the best: one seed can be told from no other, so every row is tied
    assert "n = 1 × 1 (seeds × episodes per evaluation; top-5 score per seed)." in table
    assert "**ARP" not in table and table.count(" † |") == 4 * 1
    assert "Best - row, 95% bootstrap interval (percentage points)" in table and "untestable †" in table
    assert (out / "curves.png").stat().st_size > 10_000
    assert (out / "tsne.png").stat().st_size > 10_000
