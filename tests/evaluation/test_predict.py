"""depthformer predict on a folder of synthetic frames and on a video made from them."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from depthformer.cli import EXIT_INPUT_ERROR, main
from depthformer.errors import InputError
from depthformer.evaluation.predict import PredictOptions
from depthformer.viz.ply import read_ply

H, W, N = 80, 240, 5


def _intrinsics(K: np.ndarray) -> str:
    return f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"


def _no_temporaries(folder) -> None:
    assert not [p.name for p in folder.iterdir() if p.name.startswith(".") or ".tmp" in p.name]


def _error_line(capsys) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in lines[0], lines
    return lines[0]


@pytest.fixture(scope="module")
def folder_run(tiny_checkpoint, synthetic_frames, tmp_path_factory):
    folder, K, _, _ = synthetic_frames
    out = tmp_path_factory.mktemp("predict_folder")
    code = main(["predict", "--checkpoint", str(tiny_checkpoint), "--input", str(folder), "--intrinsics",
                 _intrinsics(K), "--out", str(out), "--ply", "--accumulate", "--batch-size", "3", "--device", "cpu"])
    return code, out


def test_folder_writes_every_frame(folder_run, capsys):
    code, out = folder_run
    assert code == 0
    for i in range(N):
        png = cv2.imread(str(out / f"{i:06d}_depth.png"))
        assert png is not None and png.shape == (H, W, 3)
        depth = np.load(out / f"{i:06d}_depth.npy")
        assert depth.shape == (H, W) and depth.dtype == np.float32 and np.isfinite(depth).all() and (depth > 0).all()
        points, colors = read_ply(out / f"{i:06d}.ply")
        assert points.shape == (H * W, 3) and colors.shape == (H * W, 3)
        np.testing.assert_allclose(points[:, 2], depth.reshape(-1), rtol=1e-5)  # z-depth, camera frame
    assert not (out / "side_by_side.mp4").exists()  # frames in, no video out
    _no_temporaries(out)


def test_first_frame_uses_the_teacher_and_says_so(folder_run):
    _, out = folder_run
    report = json.loads((out / "predictions.json").read_text())
    assert [f["depth"] for f in report["frames"]] == ["teacher"] + ["multi-frame"] * (N - 1)
    assert "teacher" in report["note"] and report["frames"][0]["T_prev_cur"] is None


def test_accumulated_cloud_chains_the_predicted_poses(folder_run):
    _, out = folder_run
    report = json.loads((out / "predictions.json").read_text())
    cloud, _ = read_ply(out / "cloud.ply")
    assert cloud.shape == (N * H * W, 3)
    T_world = np.eye(4)
    for i in range(N):
        if i:
            T_world = T_world @ np.array(report["frames"][i]["T_prev_cur"])
        own, _ = read_ply(out / f"{i:06d}.ply")
        expected = own @ T_world[:3, :3].T + T_world[:3, 3]
        np.testing.assert_allclose(cloud[i * H * W : (i + 1) * H * W], expected, atol=1e-5)


def test_batch_size_does_not_change_the_depths(folder_run, tiny_checkpoint, synthetic_frames, tmp_path, capsys):
    folder, K, _, _ = synthetic_frames
    assert main(["predict", "--checkpoint", str(tiny_checkpoint), "--input", str(folder), "--intrinsics",
                 _intrinsics(K), "--out", str(tmp_path), "--batch-size", "1", "--device", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert f"predicted depth for {N} frames" in printed and "frame 0: no previous frame" in printed
    for i in range(N):
        np.testing.assert_allclose(np.load(tmp_path / f"{i:06d}_depth.npy"),
                                   np.load(folder_run[1] / f"{i:06d}_depth.npy"), rtol=1e-4, atol=1e-5)


def test_bf16_prediction_is_close_to_fp32(folder_run, tiny_checkpoint, synthetic_frames, tmp_path, capsys):
    folder, K, _, _ = synthetic_frames
    assert main(["predict", "--checkpoint", str(tiny_checkpoint), "--input", str(folder), "--intrinsics",
                 _intrinsics(K), "--out", str(tmp_path), "--precision", "bf16", "--device", "cpu"]) == 0
    capsys.readouterr()
    for i in range(N):
        bf16 = np.load(tmp_path / f"{i:06d}_depth.npy")
        fp32 = np.load(folder_run[1] / f"{i:06d}_depth.npy")
        assert bf16.dtype == np.float32 and not np.array_equal(bf16, fp32)  # it did run in bf16
        assert np.median(np.abs(bf16 / fp32 - 1)) < 0.05


def test_unknown_precision_is_refused() -> None:
    with pytest.raises(InputError, match="precision"):
        PredictOptions(precision="fp16")


def _write_video(path, images) -> bool:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (W, H))
    if not writer.isOpened():
        return False
    for image in images:
        writer.write(np.ascontiguousarray(image[..., ::-1]))
    writer.release()
    capture = cv2.VideoCapture(str(path))
    readable = capture.read()[0]
    capture.release()
    return readable


def test_video_gives_a_side_by_side_video(tiny_checkpoint, synthetic_frames, tmp_path, capsys):
    _, K, images, _ = synthetic_frames
    video = tmp_path / "drive.mp4"
    if not _write_video(video, images):
        pytest.skip("this OpenCV build cannot write and read back mp4v video")
    out = tmp_path / "out"
    assert main(["predict", "--checkpoint", str(tiny_checkpoint), "--input", str(video), "--intrinsics",
                 _intrinsics(K), "--out", str(out), "--device", "cpu"]) == 0
    assert "side-by-side video" in capsys.readouterr().out
    assert len(list(out.glob("*_depth.npy"))) == N and len(list(out.glob("*_depth.png"))) == N
    capture = cv2.VideoCapture(str(out / "side_by_side.mp4"))
    frames = []
    while (item := capture.read())[0]:
        frames.append(item[1])
    capture.release()
    assert len(frames) == N and frames[0].shape == (H, 2 * W, 3)
    _no_temporaries(out)


def test_unreadable_frame_is_named(tiny_checkpoint, synthetic_frames, tmp_path, capsys):
    folder, K, _, _ = synthetic_frames
    bad = tmp_path / "frames"
    shutil.copytree(folder, bad)
    (bad / "frame_002.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    assert main(["predict", "--checkpoint", str(tiny_checkpoint), "--input", str(bad), "--intrinsics", _intrinsics(K),
                 "--out", str(out), "--batch-size", "1", "--device", "cpu"]) == EXIT_INPUT_ERROR
    assert "frame_002.png" in _error_line(capsys)
    _no_temporaries(out)


def test_bad_intrinsics_are_named(tiny_checkpoint, synthetic_frames, tmp_path, capsys):
    folder, _, _, _ = synthetic_frames
    other_camera = tmp_path / "K_1242x375.txt"
    other_camera.write_text("721.5 0 609.6\n0 721.5 172.9\n0 0 1\n")  # a KITTI K: principal point outside 240×80
    wrong_count = tmp_path / "K5.txt"
    wrong_count.write_text("1 2 3 4 5\n")
    for spec in (other_camera, wrong_count):
        code = main(["predict", "--checkpoint", str(tiny_checkpoint), "--input", str(folder), "--intrinsics", str(spec),
                     "--out", str(tmp_path / "out"), "--device", "cpu"])
        assert code == EXIT_INPUT_ERROR and spec.name in _error_line(capsys)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_prediction_matches_cpu(folder_run, tiny_checkpoint, synthetic_frames, tmp_path):
    folder, K, _, _ = synthetic_frames
    assert main(["predict", "--checkpoint", str(tiny_checkpoint), "--input", str(folder), "--intrinsics",
                 _intrinsics(K), "--out", str(tmp_path), "--batch-size", "3", "--device", "cuda"]) == 0
    for i in range(N):
        np.testing.assert_allclose(np.load(tmp_path / f"{i:06d}_depth.npy"),
                                   np.load(folder_run[1] / f"{i:06d}_depth.npy"), rtol=1e-3, atol=1e-4)
