"""Device names are checked before anything is loaded onto them."""

from __future__ import annotations

from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from epipose_core.models import (  # noqa: E402
    CheckpointError,
    KeypointLifter,
    LifterConfig,
    load_checkpoint,
    save_checkpoint,
)
from epipose_core.models.devices import check_device, multiplies_bfloat16  # noqa: E402


def test_names_are_checked_without_a_gpu():
    assert check_device("cpu") == "cpu"
    assert check_device("cuda:3", require_available=False) == "cuda:3"
    for name in ("gpu", "cuda:", "cuda:x", "CPU"):
        with pytest.raises(ValueError, match="is not one of"):
            check_device(name, require_available=False)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_a_gpu_says_so_and_is_not_taken_for_a_corrupt_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="CUDA is not available"):
        check_device("cuda")
    checkpoint = save_checkpoint(tmp_path / "lifter.pt", KeypointLifter(LifterConfig(hidden=8)))
    with pytest.raises(CheckpointError, match="CUDA is not available") as caught:
        load_checkpoint(checkpoint, map_location="cuda")
    assert "corrupt" not in str(caught.value)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_an_index_past_the_gpus_is_named():
    count = torch.cuda.device_count()
    assert check_device("cuda:0") == "cuda:0"
    with pytest.raises(ValueError, match=f"has {count} CUDA device"):
        check_device(f"cuda:{count}")


def test_bfloat16_is_native_where_the_cpu_says_so():
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else None
    if flags is None:
        pytest.skip("no /proc/cpuinfo to read the CPU's flags from")
    assert multiplies_bfloat16("cpu") == (" avx512_bf16" in flags)
    assert multiplies_bfloat16(torch.device("meta")) is False
    assert multiplies_bfloat16("cuda") is False  # measured on a CPU only
