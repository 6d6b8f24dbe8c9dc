"""``vorslam perturb``: noisy odometry of the model's size, reference kept exactly."""

from __future__ import annotations

import numpy as np
import pytest

from vorslam.cli.main import main
from vorslam.geometry import compose, relative, wrap_angle
from vorslam.io.carmen_writer import CarmenWriter
from vorslam.io.logs import open_log
from vorslam.io.tum import read_tum
from vorslam.scan import Scan
from vorslam.sim.perturb import ProportionalNoise, perturb_log


def corrected_log(path, steps: int = 3000) -> np.ndarray:
    """A log whose odometry is a known smooth trajectory (0.1 m and 2° per step)."""
    angles = np.linspace(-np.pi / 2, np.pi / 2, 181)
    poses = [np.array([1.0, 2.0, 0.3])]
    for _ in range(steps - 1):
        poses.append(compose(poses[-1], np.array([0.1, 0.0, np.deg2rad(2.0)])))
    with CarmenWriter(path) as writer:
        for k, pose in enumerate(poses):
            ranges = np.full(181, 3.0)
            writer.robotlaser1(Scan(index=k, timestamp=0.1 * k, angles=angles, ranges=ranges,
                                    valid=np.ones(181, bool), odometry=pose, max_range=50.0,
                                    sensor="sick", stamp=f"{1000 + 0.1 * k:.6f}"))
    return np.array(poses)


@pytest.mark.slow
def test_noise_has_the_models_size_and_the_reference_is_exact(tmp_path) -> None:
    poses = corrected_log(tmp_path / "corrected.clf")
    noise = ProportionalNoise()
    result = perturb_log(tmp_path / "corrected.clf", tmp_path / "noisy.clf",
                         np.random.default_rng(4), noise)
    reference = read_tum(result.reference)
    assert np.allclose(reference.poses, poses, atol=1e-12)
    scans = list(open_log(result.log))
    assert [s.stamp for s in scans] == list(reference.stamps)
    noisy = np.array([s.odometry for s in scans])
    true_inc = relative(poses[:-1], poses[1:])
    noisy_inc = relative(noisy[:-1], noisy[1:])
    error = noisy_inc - true_inc
    error[:, 2] = wrap_angle(error[:, 2])
    sigmas = noise.sigmas(true_inc[0])
    ratio = error.std(axis=0) / sigmas
    assert np.all(np.abs(ratio - 1) < 0.1), ratio
    assert np.all(np.abs(error.mean(axis=0)) < 3 * sigmas / np.sqrt(len(error)))
    # the scans themselves are untouched
    assert np.array_equal(scans[5].ranges, np.full(181, 3.0))


def test_same_seed_same_log(tmp_path) -> None:
    corrected_log(tmp_path / "c.clf", steps=50)
    for name in ("a", "b"):
        perturb_log(tmp_path / "c.clf", tmp_path / f"{name}.clf", np.random.default_rng(1))
    def data_lines(name: str) -> list[str]:  # the comments name the reference file
        return [line for line in (tmp_path / name).read_text().splitlines()
                if not line.startswith("#")]

    assert data_lines("a.clf") == data_lines("b.clf")


def test_cli_on_a_corrected_real_log(tmp_path, shared_data, capsys) -> None:
    out = tmp_path / "aces-s1.clf"
    assert main(["perturb", str(shared_data / "aces" / "aces-corrected.log.gz"), "-o", str(out),
                 "--seed", "1"]) == 0
    assert "440 scans" in capsys.readouterr().out
    reference = read_tum(tmp_path / "aces-s1.reference.tum")
    original = list(open_log(shared_data / "aces" / "aces-corrected.log.gz"))
    assert np.allclose(reference.poses[:, :2], [s.odometry[:2] for s in original])
    noisy = np.array([s.odometry for s in open_log(out)])
    drift = np.hypot(*(noisy[-1, :2] - reference.poses[-1, :2]))
    assert drift > 0.1, "the odometry must actually be perturbed"


def test_reference_paired_by_order_for_a_restamped_log(tmp_path) -> None:
    """A log with constant timestamps runs restamped (--time-from-index): its reference
    keeps the constant stamps, so the ATE pairs the poses in order."""
    from vorslam.cli.eval import evaluate_run_reference as evaluate_reference
    from vorslam.errors import VorSLAMError
    from vorslam.io.tum import write_tum

    rng = np.random.default_rng(5)
    truth = np.cumsum(rng.normal(0.0, 0.3, (40, 3)), axis=0)
    run = tmp_path / "run"
    run.mkdir()
    shifted = truth.copy()
    shifted[:, 0] += 0.1 * np.sign(np.sin(np.arange(40)))  # 0.1 m off, not alignable away
    write_tum(run / "trajectory.tum", [f"{0.1 * k:.1f}" for k in range(40)], shifted)
    write_tum(tmp_path / "ref.tum", ["1000.0"] * 40, truth)
    ate = evaluate_reference(run, tmp_path / "ref.tum", pair_by_order=True)
    assert ate.matched == 40 and 0.05 < ate.error.rmse <= 0.1 + 1e-9
    with pytest.raises(VorSLAMError, match="no reference timestamp"):
        evaluate_reference(run, tmp_path / "ref.tum")  # by time: nothing within 1 ms
    write_tum(tmp_path / "short.tum", ["1000.0"] * 39, truth[:39])
    with pytest.raises(VorSLAMError, match="cannot pair them by order"):
        evaluate_reference(run, tmp_path / "short.tum", pair_by_order=True)
