"""The real pretrained ESPNet: strict loading, the README's figures on the real Cityscapes frame."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from evmap.mapping.map_files import MapFileError
from evmap.perception.espnet import load_espnet, load_espnet_segmenter

FRAME = "cityscapes-frame/frankfurt_000000_000294_"


@pytest.fixture(scope="module")
def models(shared_data) -> Path:
    path = shared_data.parent / "models" / "espnet"
    if not path.is_dir():
        pytest.skip(f"{path} is absent")
    return path


def test_clean_frame_matches_the_published_figures(models, shared_data, tmp_path):
    from evmap.tools.lab.eval_segmenter import run

    r = run(models / "espnet_p_2_q_8.pth", shared_data / f"{FRAME}leftImg8bit_full.png",
            shared_data / f"{FRAME}gtFine_labelTrainIds.png", tmp_path / "r.json", severities=())  # fmt: skip
    assert r["pixel_accuracy"] == pytest.approx(0.834, abs=0.01)  # models/espnet/README.md
    assert r["miou"] == pytest.approx(0.605, abs=0.01)
    assert 0 < r["ece"] < 0.2 and r["nll"] > 0
    assert r["mean_ignorance_wrong"] > r["mean_ignorance_correct"]  # wrong pixels are less certain
    assert 0.7 < r["auroc_ignorance_wrong"] < 0.8  # README: 0.750 with the exp rule
    assert (tmp_path / "r.json").is_file()


def test_both_weight_files_load_strictly(models):
    seg, names = load_espnet_segmenter(models / "espnet_p_2_q_8.pth")
    assert len(names) == 19 and names[0] == "road" and names[-1] == "bicycle"
    camvid = load_espnet(models / "espnet_p_2_q_8_camvid.pth")
    assert camvid.classifier.weight.shape[0] == 12

    # every value of the files is used (README: 358,193 and 368,341 values)
    def values(net):  # num_batches_tracked is not in the released files
        return sum(
            v.numel() for k, v in net.state_dict().items() if not k.endswith("num_batches_tracked")
        )

    assert values(camvid) == 358_193 and values(seg.net.net) == 368_341
    with torch.inference_mode():
        e = seg(torch.rand(1, 3, 60, 100))  # sides not divisible by 8 are padded
    assert e.shape == (1, 19, 60, 100) and (e >= 0).all()


def test_wrong_or_truncated_weights_fail_clearly(models, tmp_path):
    (tmp_path / "trunc.pth").write_bytes((models / "espnet_p_2_q_8.pth").read_bytes()[:4096])
    with pytest.raises(MapFileError, match="trunc.pth: not a readable"):
        load_espnet(tmp_path / "trunc.pth")
    state = torch.load(models / "espnet_p_2_q_8_camvid.pth", map_location="cpu", weights_only=True)
    state.pop("encoder.level3.4.d8.conv.weight")
    torch.save(state, tmp_path / "missing_key.pth")
    with pytest.raises(MapFileError, match="missing_key.pth: weights do not match ESPNet"):
        load_espnet(tmp_path / "missing_key.pth")
    torch.save({"weight": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(MapFileError, match="not an ESPNet state dict"):
        load_espnet(tmp_path / "other.pth")
    with pytest.raises(MapFileError, match="not found"):
        load_espnet(tmp_path / "none.pth")
