"""Training losses on analytic depth maps."""
import math

import pytest

torch = pytest.importorskip("torch", reason="torch is the `train` extra; `make test` installs it")

from models.losses import grad_loss, log_l1, multiview_loss, normals_loss, total_loss  # noqa: E402

H, W = 24, 32
K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])[None]


def plane(a=0.0, b=0.0, c=2.0):
    """Depth of the plane z = c + a*x + b*y seen from the origin (x, y in the camera frame)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    rx, ry = (u - 15.5) / 30.0, (v - 11.5) / 30.0
    return (c / (1 - a * rx - b * ry))[None, None]


def test_perfect_prediction_costs_nothing():
    g = plane(0.3, -0.2)
    total, parts = total_loss([torch.log(g)], g, K)
    assert set(parts) == {"log_l1", "grad", "normals"}
    assert total.item() < 1e-5 and all(v < 1e-5 for v in parts.values())
    src_T = torch.eye(4)[None, None].clone()
    src_T[0, 0, 0, 3] = 0.1
    # a source without ground truth gives nothing to compare
    assert multiview_loss(g, K, torch.eye(4)[None], torch.zeros(1, 1, 1, H, W), src_T).item() == 0


def test_log_l1_scales_and_weights():
    g = plane()
    off = math.log(1.1)
    fine = torch.log(g) + off
    coarse = torch.log(g[..., ::2, ::2]) + 2 * off
    assert log_l1([fine], g).item() == pytest.approx(off, rel=1e-4)
    assert log_l1([fine, coarse], g).item() == pytest.approx(off + 2 * off / 2, rel=1e-4)
    holes = g.clone()
    holes[..., :5] = 0
    assert log_l1([fine], holes).item() == pytest.approx(off, rel=1e-4)  # invalid pixels ignored


def test_gradient_loss_ignores_offsets_but_not_slopes():
    g = plane(0.2, 0.1)
    assert grad_loss(g + 0.5, g).item() < 1e-6
    assert grad_loss(plane(-0.3, 0.1), g).item() > 1e-3


def test_normals_loss_sees_orientation_not_distance():
    g = plane(0.4, 0.0, 2.0)
    assert normals_loss(plane(0.4, 0.0, 3.0), g, K).item() < 1e-4      # parallel plane further away
    tilted = normals_loss(plane(-0.4, 0.0, 2.0), g, K).item()
    assert tilted > 0.02


def test_multiview_loss_checks_geometry():
    """Current camera at the origin, a source camera 0.2 m to the right, both seeing the wall
    z = 2: the right depth reprojects onto the source's ground truth, a wrong one does not."""
    g = plane(0, 0, 2.0)
    T = torch.eye(4)[None]
    src_T = torch.eye(4)[None, None].clone()
    src_T[0, 0, 0, 3] = 0.2
    src_gt = plane(0, 0, 2.0)[:, None]           # fronto-parallel wall: same depth map at x = 0.2
    assert multiview_loss(g, K, T, src_gt, src_T).item() < 1e-5
    assert multiview_loss(g * 1.2, K, T, src_gt, src_T).item() == pytest.approx(math.log(1.2), rel=0.05)
