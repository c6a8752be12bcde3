"""Device and precision choice: what auto picks on which hardware, and the errors for what is absent."""

import pytest
import torch

from arpctl.train.devices import Precision, cpu_runs_bf16_natively, resolve_precision
from arpctl.util.errors import ArpctlError, UsageError

CPU = torch.device("cpu")


def cpuinfo(tmp_path, flags: str):
    path = tmp_path / "cpuinfo"
    path.write_text(f"processor\t: 0\nvendor_id\t: AuthenticAMD\nflags\t\t: fpu sse2 avx2 {flags}\n\n")
    return str(path)


@pytest.mark.parametrize("flags, native", [("", False), ("avx512f avx512bw", False),
                                           ("avx512f avx512_bf16", True), ("amx_tile amx_bf16", True)])
def test_native_bf16_is_read_from_the_cpu_flags(tmp_path, flags, native):
    assert cpu_runs_bf16_natively(cpuinfo(tmp_path, flags)) is native


def test_an_unreadable_cpuinfo_means_no_native_bf16(tmp_path):
    assert cpu_runs_bf16_natively(str(tmp_path / "missing")) is False


@pytest.mark.parametrize("native, expected", [(False, "fp32"), (True, "bf16")])
def test_auto_on_the_cpu_uses_bf16_only_where_it_is_native(monkeypatch, native, expected):
    import arpctl.train.devices as devices

    monkeypatch.setattr(devices, "cpu_runs_bf16_natively", lambda: native)
    precision = resolve_precision("auto", CPU)
    assert precision.name == expected and precision.grad_scaler() is None


def test_this_avx2_machine_trains_in_fp32_by_default():
    # the machine the suite runs on has no AVX512-BF16/AMX: emulated bf16 would be ~6x slower
    if cpu_runs_bf16_natively():
        pytest.skip("this CPU has native bfloat16")
    assert resolve_precision("auto", CPU).name == "fp32"


def test_forced_precisions_on_the_cpu():
    assert resolve_precision("bf16", CPU).dtype is torch.bfloat16
    assert resolve_precision("fp32", CPU).dtype is None
    with pytest.raises(UsageError, match="fp16 is for CUDA"):
        resolve_precision("fp16", CPU)


def test_autocast_follows_the_precision():
    x = torch.randn(4, 4)
    with Precision("bf16", "cpu").autocast():
        assert (x @ x).dtype is torch.bfloat16
    with Precision("fp32", "cpu").autocast():
        assert (x @ x).dtype is torch.float32


def test_device_names_and_the_cpu_fallback():
    from arpctl.train.devices import resolve_device

    assert resolve_device("cpu") == CPU
    if not torch.cuda.is_available():
        assert resolve_device("auto") == CPU
        for name in ("cuda", "cuda:1"):
            with pytest.raises(ArpctlError, match=f"--device {name}: CUDA is not available"):
                resolve_device(name)
    for bad in ("gpu", "cuda:x", "cpu:0", ""):
        with pytest.raises(UsageError, match="--device"):
            resolve_device(bad)


def test_batches_stay_where_they_are_on_the_cpu():
    from arpctl.train.devices import to_device

    batch = {"actions": torch.zeros(2, 3), "images": {"cam": torch.zeros(2, 4, 4, 3, dtype=torch.uint8)}}
    assert to_device(batch, CPU) is batch  # no copy per sample, nor per batch
