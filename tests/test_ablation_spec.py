import pytest

from arpctl.ablate.specs import BASELINES, SPEC_DIR, list_specs, load_spec
from arpctl.util.errors import UsageError


def test_all_four_paper_tables_are_listed():
    assert list_specs() == ["core", "head", "irh-steps", "quantizer"]


def _rows(spec):
    return [(v.label, v.args) for v in spec.variants]


def test_core_is_align_by_irh_with_check_marks():
    spec = load_spec("core")
    assert spec.marker_columns == ["Align", "IRH"]
    assert [(v.markers["Align"], v.markers["IRH"]) for v in spec.variants] == [
        (False, False), (True, False), (False, True), (True, True)]
    for v in spec.variants:
        # IRH off is the "none" head; alignment off is a zero weight.
        assert v.args[v.args.index("--head") + 1] == ("irh" if v.markers["IRH"] else "none")
        assert ("--align-weight" in v.args) != v.markers["Align"]
        if not v.markers["Align"]:
            assert v.args[v.args.index("--align-weight") + 1] == "0"
    assert spec.default_variant.markers == {"Align": True, "IRH": True}
    assert spec.default_variant.paper == {"LIBERO-Long": 83.6, "Meta-World(Hard)": 65.8}
    assert spec.variant("none").paper == {"LIBERO-Long": 71.1, "Meta-World(Hard)": 40.7}


def test_quantizer_table_as_in_the_paper():
    spec = load_spec("quantizer")
    assert _rows(spec) == [
        ("VQ", ["--quantizer", "vq"]),
        ("LFQ", ["--quantizer", "lfq"]),
        ("Obs-Cond.", ["--quantizer", "fsq", "--decoder", "obs-cond", "--align-weight", "0"]),
        ("Ours (FSQ)", ["--quantizer", "fsq"]),
    ]
    assert spec.default_variant.name == "fsq"
    assert spec.marker_columns == []
    assert [v.paper["Meta-World(Hard)"] for v in spec.variants] == [62.1, 63.2, 62.4, 65.8]


def test_head_table_as_in_the_paper():
    spec = load_spec("head")
    assert _rows(spec) == [("MLP", ["--head", "mlp"]), ("DDPM", ["--head", "ddpm"]),
                           ("Flow matching", ["--head", "flow"]), ("IRH", ["--head", "irh"])]
    assert spec.default_variant.label == "IRH"
    assert [v.paper["LIBERO-Long"] for v in spec.variants] == [80.3, 74.6, 80.0, 83.6]


def test_irh_steps_table_as_in_the_paper():
    spec = load_spec("irh-steps")
    assert _rows(spec) == [(label, ["--head", "irh", "--irh-steps", k]) for label, k in [
        ("1 Step(MLP)", "1"), ("2 Steps(IRH)", "2"), ("3 Steps", "3"), ("5 Steps", "5")]]
    assert spec.default_variant.args[-1] == "2"


@pytest.mark.parametrize("name", ["core", "head", "irh-steps", "quantizer"])
def test_every_table_has_one_default_slug_names_and_caption(name):
    spec = load_spec(name)
    assert sum(v.default for v in spec.variants) == 1
    assert spec.metric.key == "success_rate" and spec.metric.unit == "%" and spec.metric.higher_is_better
    assert spec.title and spec.caption
    assert len({v.name for v in spec.variants}) == len(spec.variants) == 4
    assert all("/" not in v.name and " " not in v.name for v in spec.variants)


def test_load_by_path_equals_load_by_name():
    assert load_spec(SPEC_DIR / "head.toml") == load_spec("head")


def test_unknown_table_lists_the_valid_names():
    with pytest.raises(UsageError, match="unknown ablation table 'cores'.*core, head, irh-steps, quantizer"):
        load_spec("cores")


def test_unknown_variant_lists_the_valid_names():
    with pytest.raises(UsageError, match="no variant 'ARP'.*none, align, irh, arp"):
        load_spec("core").variant("ARP")


GOOD = """
title = "t"
[metric]
key = "success_rate"
[[variants]]
name = "a"
label = "A"
args = []
default = true
"""


def _write(tmp_path, text):
    path = tmp_path / "spec.toml"
    path.write_text(text)
    return path


def test_minimal_spec_in_a_file(tmp_path):
    spec = load_spec(_write(tmp_path, GOOD))
    assert spec.name == "spec" and spec.default_variant.label == "A" and spec.metric.unit == "%"
    assert spec.baselines == []


def test_a_spec_can_declare_a_baseline_row(tmp_path):
    spec = load_spec(_write(tmp_path, 'baselines = ["bc", "bc"]\n' + GOOD))
    assert spec.baselines == ["bc"]


@pytest.mark.parametrize("text, message", [
    ("colour = 1\n" + GOOD, "unknown key colour"),
    (GOOD.replace('args = []', 'args = []\nflags = []'), r"unknown key variants\[0\]\.flags"),
    (GOOD.replace("default = true", "default = false"), "exactly one with default = true"),
    (GOOD + '[[variants]]\nname = "a"\nlabel = "B"\nargs = []\n', "duplicate name a"),
    (GOOD.replace('name = "a"', 'name = "A b"'), "expected a slug"),
    (GOOD.replace("args = []", 'args = "--head mlp"'), r"variants\[0\]\.args: expected list"),
    (GOOD.replace("args = []", "args = [1]"), r"args\[\]: expected str"),
    (GOOD.replace('key = "success_rate"', 'key = "s"\nunit = "ms"'), "metric.unit"),
    (GOOD.replace('title = "t"', 'marker_columns = ["Align"]\ntitle = "t"'), "markers: expected exactly"),
    (GOOD.replace('title = "t"\n', ""), "missing key title"),
    ("title = [", "not valid TOML"),
    ('baselines = ["bcc"]\n' + GOOD, r"baselines: unknown baseline 'bcc' \(expected one of bc\)"),
    ('baselines = "bc"\n' + GOOD, "baselines: expected list"),
    (GOOD.replace('name = "a"', 'name = "baseline-bc"'), "reserved for a baseline"),
])
def test_bad_specs_name_the_field(tmp_path, text, message):
    with pytest.raises(UsageError, match=message):
        load_spec(_write(tmp_path, text))


def test_every_variant_parses_as_train_flags():
    import argparse

    from arpctl.commands import train

    parser = argparse.ArgumentParser()
    train.add_arguments(parser)
    parsed = {(name, v.name): parser.parse_args(["data/x", "--out", "runs/x", *v.args])
              for name in list_specs() for v in load_spec(name).variants}
    for v in load_spec("core").variants:
        args = parsed["core", v.name]
        assert (args.align_weight == 0.0) != v.markers["Align"]
        assert (args.head == "none") != v.markers["IRH"]
    obs = parsed["quantizer", "obs-cond"]
    assert (obs.quantizer, obs.decoder, obs.align_weight) == ("fsq", "obs-cond", 0.0)
    assert [parsed["irh-steps", f"steps-{k}"].irh_steps for k in (1, 2, 3, 5)] == [1, 2, 3, 5]
    assert [parsed["head", h].head for h in ("mlp", "ddpm", "flow", "irh")] == ["mlp", "ddpm", "flow", "irh"]
    for baseline in BASELINES.values():  # a baseline's flags are train flags too
        assert parser.parse_args(["data/x", "--out", "runs/x", *baseline.args]).policy == "bc"
