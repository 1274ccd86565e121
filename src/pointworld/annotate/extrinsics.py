"""External-camera extrinsics (A.5.2): initialisation and robot-depth refinement.

Initialisation: the dataset's values by default; `init_from_wrist_chain` is the paper's VGGT route
(T_E0<-B from the wrist chain averaged over frames, then T_Ci<-B = T_E0<-Ci^-1 T_E0<-B), fed by any
multi-view pose estimator (pointworld.annotate.adapters.VGGTPoses).

Refinement: a 6-DoF update per external camera, T_base_cam <- T_base_cam exp(delta) (the error lives in
the camera frame), shared by all frames, optimised for all cameras on the robot-depth reprojection L1 of
A.5.2: by default damped Gauss-Newton on the truncated L1 (IRLS; tens of steps, converged), or A.5.2's
first-order Adam steps (RefineConfig.solver). Robot surface points (all links, sampled on the visual
meshes) are carried by forward kinematics of the recorded joints, projected through the current
extrinsics, z-buffered and deduplicated per pixel (the nearest point of a pixel is the one the camera
sees); the observed depth is read bilinearly at the projection, so the loss has gradients across the
image as well as along the optical axis. Supervision: observed depth in [0.3, 2.0] m, |residual| below
`gate` (pixels where a scene object hides the robot, or the robot's silhouette spills onto background);
camera-frame pairs with fewer than `min_pixels` robot pixels are dropped before refinement (for every
camera, as A.5.2).
RefineConfig.both_views (off by default) adds each pair's right view (right-referenced depth, the right camera
posed by the left pose and the baseline) to the same per-camera update.
Parameters are scaled (1 unit = 1 cm, 1 degree) so one learning rate suits both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from pointworld.geometry.cameras import project_points_torch
from pointworld.robots.embodiments import Embodiment
from pointworld.robots.surface import SurfaceSample, sample_link_surfaces
from pointworld.types import CameraIntrinsics

TRUSTED_DEPTH = (0.3, 2.0)
"""A.5.2: observed robot depth used for refinement (m)."""


@dataclass(frozen=True)
class RefineConfig:
    """Robot-depth refinement settings."""

    iterations: int = 200
    """Adam steps."""
    lr: float = 0.05
    """Adam learning rate in scaled units (0.05 = at most ~0.5 mm / 0.05 deg per step); cosine-decayed."""
    translation_unit: float = 0.01
    """Metres per translation parameter unit."""
    rotation_unit_deg: float = 1.0
    """Degrees per rotation parameter unit."""
    trusted_depth: tuple[float, float] = TRUSTED_DEPTH
    """Observed depth range that supervises (m)."""
    min_pixels: int = 2000
    """Camera-frame pairs with fewer valid robot pixels are dropped (for all cameras)."""
    gate: float = 0.03
    """Residuals larger than this (m) are ignored (occluded robot, silhouette on background; the Gauss-Newton
    objective is the L1 truncated here). 0.08 let stereo's fattened silhouettes pull: 0.03 brought the worst
    of 6 held-out cameras from 5.9 to 4.6 mm."""
    zbuffer_tol: float = 0.01
    """A robot point is visible if within this (m) of its pixel's nearest robot point."""
    interior: int = 0
    """Only pixels at least this many pixels inside the robot's silhouette (and its depth edges) supervise:
    stereo depth is least reliable at depth discontinuities. 0 keeps edge pixels too."""
    interior_jump: float = 0.03
    """A depth step (m) of the rendered robot within the interior window counts as an edge."""
    max_frames: int = 10
    """Frames used (evenly spread over the episode); more adds little once the robot has moved."""
    robot_points: int = 60000
    """Surface points sampled on the robot's links."""
    seed: int = 0
    """Seed of the surface sample."""
    solver: str = "gauss_newton"
    """'gauss_newton': damped Gauss-Newton (Levenberg-Marquardt) on the same L1 objective by iteratively
    reweighted least squares, the z-buffer redone every step; converges in tens of steps where Adam's
    first-order steps crawl along the poorly conditioned rotation-translation direction (200 Adam steps
    stopped 4-8 mm short on held-out episodes, 800 reached ~2.5 mm). 'adam': A.5.2's first-order steps
    (iterations, lr, cosine decay)."""
    gn_iterations: int = 100
    """Gauss-Newton steps at most (stops earlier once no camera moves more than 10 um / 0.001 deg). Most
    held-out episodes converge in 14-41 steps; at 30, one 640 x 360 camera had stopped at 7.3 mm / 1.1 deg
    that converged to 0.9 mm / 0.21 deg in 41."""
    gn_tap_jump: float = 0.02
    """Gauss-Newton: points whose four bilinear depth taps span more than this (m) are left out of the step
    (across a depth edge the image gradient is a step, not a slope, and would swamp the normal equations)."""
    irls_eps: float = 0.002
    """IRLS weight 1 / max(|r|, eps) (m): residuals below eps weigh as if eps (a smoothed L1)."""
    visibility_every: int = 10
    """Steps between z-buffer passes: which robot points supervise is decided on the whole sample every
    this many steps and kept in between (a step moves a camera by under a millimetre, so the visible set
    hardly changes), and each step projects only those points. 1 = every step."""
    both_views: bool = False
    """Supervise each external camera with both views of its stereo pair: the left-referenced depth seen
    from the left camera and the right-referenced depth seen from the right camera (the left pose composed
    with the rectified baseline, +baseline along the left camera's x axis), one 6-DoF update per camera
    shared by the two. The idea: the one-sided part of stereo's errors at the robot's silhouette (half-
    occlusions) sits on opposite sides in the two maps, so its pull on the pose would cancel. Needs
    refine_extrinsics(depth_right=..., baselines=...). Off, as measured: on 15 held-out
    sim episodes (seeds 221-223, 231-236, 241-246) it fixed the left view's two misses but made five others
    (25 instead of 28 of 30 cameras within 5 mm / 0.5 deg, worst 9.2 mm): SGBM's fattening runs all round
    the robot (up and down as much as sideways) and the right-referenced map has biases of its own."""


def robot_surface(embodiment: Embodiment, num_points: int, seed: int = 0) -> SurfaceSample:
    """Points on every link with visual geometry (arm and gripper), in link frames."""
    model = embodiment.model
    links = sorted({model.body(int(model.geom_bodyid[g])).name for g in range(model.ngeom)} - {"world"})
    return sample_link_surfaces(model, links, num_points, np.random.default_rng(seed))


def robot_points_base(embodiment: Embodiment, sample: SurfaceSample, qpos: np.ndarray) -> np.ndarray:
    """qpos (F, nq) -> (F, P, 3) float64 surface points in the base frame."""
    poses = embodiment.link_poses(qpos)  # (F, nbody, 4, 4)
    per = poses[:, sample.body]  # (F, P, 4, 4)
    return np.einsum("fpij,pj->fpi", per[..., :3, :3], sample.points) + per[..., :3, 3]


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) rotation matrices (Rodrigues, safe at zero)."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    theta = torch.sqrt(theta2 + 1e-24)
    K = torch.zeros(*w.shape[:-1], 3, 3, dtype=w.dtype, device=w.device)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K = K - K.transpose(-1, -2)
    small = theta2 < 1e-12
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / torch.clamp(theta2, min=1e-24))
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def apply_update(T_base_cam: torch.Tensor, delta: torch.Tensor, cfg: RefineConfig) -> torch.Tensor:
    """T (V, 4, 4) and scaled 6-DoF updates delta (V, 6) = [rotation (deg units), translation (cm units)]
    -> T exp(delta) (V, 4, 4)."""
    w = delta[:, :3] * np.deg2rad(cfg.rotation_unit_deg)
    t = delta[:, 3:] * cfg.translation_unit
    U = torch.zeros_like(T_base_cam)
    U[:, :3, :3] = so3_exp(w)
    U[:, :3, 3] = t
    U[:, 3, 3] = 1.0
    return T_base_cam @ U


@dataclass
class RobotPixels:
    """Per camera-frame robot pixels under some extrinsics: observed and predicted depth at each.

    obs, pred: (K,) tensors; cam, frame, point: (K,) int64 indices of each pixel's camera, frame and robot point."""

    obs: torch.Tensor
    pred: torch.Tensor
    cam: torch.Tensor
    frame: torch.Tensor
    point: torch.Tensor


def _project(points: torch.Tensor, T_base_cam: torch.Tensor, K: torch.Tensor):
    """points (F, P, 3) base frame, T_base_cam (V, 4, 4), K (V, 3, 3) -> u, v, z: (V, F, P) each."""
    uv, z = project_points_torch(points.reshape(-1, 3), K, T_base_cam)  # (V, F P, 2), (V, F P)
    shape = (T_base_cam.shape[0], *points.shape[:2])
    return uv[..., 0].reshape(shape), uv[..., 1].reshape(shape), z.reshape(shape)


@torch.no_grad()
def visible_robot_points(points: torch.Tensor, T_base_cam: torch.Tensor, K: torch.Tensor, depth: torch.Tensor,
                         cfg: RefineConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(cam, frame, point) int64 (K,) indices of the robot points that supervise under T_base_cam: each the
    nearest robot point of its pixel, whose observed depth is trusted (and interior, when cfg.interior).

    points: (F, P, 3) base frame; T_base_cam: (V, 4, 4); K: (V, 3, 3); depth: (V, F, H, W) observed, 0 = invalid.
    """
    V, Fn, H, W = depth.shape
    u, v, z = _project(points, T_base_cam, K)
    ui, vi = torch.round(u).long(), torch.round(v).long()
    inside = (z > 1e-3) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    pix = (torch.arange(V)[:, None, None] * Fn + torch.arange(Fn)[None, :, None]) * (H * W) + vi * W + ui
    pix = torch.where(inside, pix, torch.zeros_like(pix))
    zk = torch.where(inside, z, torch.full_like(z, float("inf")))
    zbuf = torch.full((V * Fn * H * W,), float("inf"), dtype=z.dtype)
    zbuf.scatter_reduce_(0, pix.reshape(-1), zk.reshape(-1), reduce="amin")
    # Points are samples, so some pixels of a front surface hold only a point of a surface behind it:
    # compare with the nearest point in a 3x3 neighbourhood (min-pooled z-buffer) to drop those too.
    zimg = zbuf.reshape(V * Fn, 1, H, W)
    zimg = torch.where(torch.isinf(zimg), torch.full_like(zimg, 1e6), zimg)
    zmin = -F.max_pool2d(-zimg, 3, stride=1, padding=1)
    nearest = inside & (zk <= zbuf[pix] + 1e-9) & (zk <= zmin.reshape(-1)[pix] + cfg.zbuffer_tol)
    if cfg.interior > 0:
        k = 2 * cfg.interior + 1
        # on the hole-filled z-buffer (points are samples: the raw one has gaps inside the silhouette)
        zlo = -F.max_pool2d(-zmin, k, stride=1, padding=cfg.interior)
        zhi = F.max_pool2d(zmin, k, stride=1, padding=cfg.interior)
        flat = (zhi - zlo).reshape(-1)[pix]
        nearest &= flat < cfg.interior_jump  # no silhouette (1e6) or depth edge in the window
    obs_near = depth.reshape(-1)[pix]
    lo, hi = cfg.trusted_depth
    keep = nearest & (obs_near >= lo) & (obs_near <= hi)
    return keep.nonzero(as_tuple=True)


def _depth_at(points: torch.Tensor, T_point: torch.Tensor, K: torch.Tensor, depth: torch.Tensor,
              idx: tuple[torch.Tensor, torch.Tensor, torch.Tensor], cfg: RefineConfig):
    """Core of robot_pixels_at with one camera pose per chosen point: T_point (K, 4, 4) camera -> base.

    Returns obs (K,) bilinear observed depth, z (K,) predicted depth and ok (K,) bool (trusted, and the
    bilinear and nearest-pixel depths agree within cfg.gate)."""
    V, Fn, H, W = depth.shape
    cam_i, frame_i, point_i = idx
    # each point through its own pose: K "views" of one point each
    uv, z = project_points_torch(points[frame_i, point_i][:, None], K[cam_i], T_point)  # (K, 1, 2), (K, 1)
    u, v, z = uv[:, 0, 0], uv[:, 0, 1], z[:, 0]
    img = cam_i * Fn + frame_i  # (K,) image index in the (V * F) stack
    flat = depth.reshape(-1)
    with torch.no_grad():
        ui = torch.round(u).long().clamp(0, W - 1)
        vi = torch.round(v).long().clamp(0, H - 1)
        obs_near = flat[(img * H + vi) * W + ui]
    # bilinear observed depth at the projection (gradients flow through u, v), by hand: one tap set per point
    x0f, y0f = torch.floor(u.detach()), torch.floor(v.detach())
    ax, ay = u - x0f, v - y0f
    x0 = x0f.long().clamp(0, W - 1)
    y0 = y0f.long().clamp(0, H - 1)
    x1, y1 = (x0 + 1).clamp(max=W - 1), (y0 + 1).clamp(max=H - 1)
    base = img * H
    d00, d01 = flat[(base + y0) * W + x0], flat[(base + y0) * W + x1]
    d10, d11 = flat[(base + y1) * W + x0], flat[(base + y1) * W + x1]
    obs = (d00 * (1 - ax) + d01 * ax) * (1 - ay) + (d10 * (1 - ax) + d11 * ax) * ay
    with torch.no_grad():
        lo, hi = cfg.trusted_depth
        ok = ((obs - obs_near).abs() < cfg.gate) & (obs_near >= lo) & (obs_near <= hi)
        taps = torch.stack([d00, d01, d10, d11])
        spread = taps.amax(0) - taps.amin(0)  # (K,) depth step under the bilinear taps
    return obs, z, ok, spread


def robot_pixels_at(points: torch.Tensor, T_base_cam: torch.Tensor, K: torch.Tensor, depth: torch.Tensor,
                    idx: tuple[torch.Tensor, torch.Tensor, torch.Tensor], cfg: RefineConfig) -> RobotPixels:
    """Observed and predicted depth of the chosen robot points idx = (cam, frame, point), differentiable in
    T_base_cam: only these points are projected, so an optimiser step costs the supervising pixels, not the
    whole sample. Points whose bilinear depth disagrees with the nearest pixel's by more than cfg.gate (a tap
    on an invalid pixel or across a depth edge) are dropped. Shapes as in visible_robot_points."""
    obs, z, ok, _ = _depth_at(points, T_base_cam[idx[0]], K, depth, idx, cfg)
    return RobotPixels(obs[ok], z[ok], idx[0][ok], idx[1][ok], idx[2][ok])


def robot_pixels(points: torch.Tensor, T_base_cam: torch.Tensor, K: torch.Tensor, depth: torch.Tensor,
                 cfg: RefineConfig) -> RobotPixels:
    """Project robot points and read the observed depth there: visible_robot_points, then robot_pixels_at.

    points: (F, P, 3) base frame; T_base_cam: (V, 4, 4); K: (V, 3, 3); depth: (V, F, H, W) observed, 0 = invalid.
    Differentiable in T_base_cam (the z-buffer and validity are decided without gradients).
    """
    idx = visible_robot_points(points, T_base_cam.detach(), K, depth, cfg)
    return robot_pixels_at(points, T_base_cam, K, depth, idx, cfg)


def reprojection_l1(px: RobotPixels, gate: float | None = None) -> torch.Tensor:
    """Mean |observed - predicted| depth over robot pixels (residuals above gate ignored when given)."""
    r = (px.obs - px.pred).abs()
    if gate is not None:
        r = r[r.detach() < gate]
    return r.mean() if r.numel() else r.sum()


@dataclass
class RefineResult:
    """T_base_cam: (V, 4, 4) refined extrinsics; frames: frame indices used; history: loss per step (m);
    pixels_per_camera: valid robot pixels per camera at the start; l1_before / l1_after (m)."""

    T_base_cam: np.ndarray
    frames: np.ndarray
    history: list[float]
    pixels_per_camera: list[int]
    l1_before: float
    l1_after: float


def select_frames(counts: np.ndarray, min_pixels: int) -> np.ndarray:
    """Frames whose robot pixel count (V, F) reaches min_pixels in every camera."""
    return np.nonzero((counts >= min_pixels).all(0))[0]


def stereo_views(V: int, baselines: list[float] | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The views that supervise V external cameras: owner (V',) int64, the camera whose pose each view
    follows, and offset (V', 4, 4) float32, view -> camera frame (view pose = T_base_cam[owner] @ offset).
    baselines None: the V left views (identity offsets); else the V left views then the V right views, the
    right camera at +baseline along the left camera's x axis (the rectified pair's convention)."""
    eye = torch.eye(4, dtype=torch.float32)
    if baselines is None:
        return torch.arange(V), eye.expand(V, 4, 4).clone()
    if len(baselines) != V or not all(np.isfinite(b) and b > 0 for b in baselines):
        raise ValueError(f"baselines: expected {V} positive stereo baselines (m), got {baselines}")
    right = eye.expand(V, 4, 4).clone()
    right[:, 0, 3] = torch.as_tensor(np.asarray(baselines, dtype=np.float32))
    return torch.arange(V).repeat(2), torch.cat([eye.expand(V, 4, 4), right])


def refine_extrinsics(T_init: np.ndarray, intrinsics: list[CameraIntrinsics], depth: np.ndarray,
                      points: np.ndarray, cfg: RefineConfig | None = None, depth_right: np.ndarray | None = None,
                      baselines: list[float] | None = None) -> RefineResult:
    """Jointly refine V external cameras on robot-depth reprojection L1.

    T_init: (V, 4, 4) base-frame extrinsics (camera -> base); depth: (V, F, H, W) observed metric depth
    (0 = invalid); points: (F, P, 3) robot surface points in the base frame at the same F frames.
    cfg.both_views: depth_right (V, F, H, W) is each pair's right-referenced depth (same intrinsics) and
    baselines (V,) m the pairs' baselines; the right views supervise the same per-camera update.
    pixels_per_camera then counts both views of a camera.
    """
    cfg = cfg or RefineConfig()
    T_init = np.asarray(T_init, dtype=np.float64)
    V, Fn = depth.shape[:2]
    if T_init.shape != (V, 4, 4) or len(intrinsics) != V:
        raise ValueError(f"T_init/intrinsics: expected {V} cameras (from depth), got {T_init.shape} and "
                         f"{len(intrinsics)} intrinsics")
    if points.shape[0] != Fn:
        raise ValueError(f"points: expected {Fn} frames (from depth), got {points.shape}")
    if cfg.both_views:
        if depth_right is None or baselines is None:
            raise ValueError("depth_right/baselines: RefineConfig.both_views needs the right-referenced depth "
                             "and the stereo baselines")
        if np.shape(depth_right) != np.shape(depth):
            raise ValueError(f"depth_right: expected the shape of depth {depth.shape}, got {np.shape(depth_right)}")
        depth = np.concatenate([np.asarray(depth), np.asarray(depth_right)])
    owner, offset = stereo_views(V, baselines if cfg.both_views else None)
    # float32 is plenty for millimetres at a few metres and halves the work of the inner loop
    T0 = torch.as_tensor(T_init, dtype=torch.float32)
    # per view (V' = V, or 2V with the right views): intrinsics and observed depth
    K = torch.as_tensor(np.stack([k.K for k in intrinsics]), dtype=torch.float32)[owner]
    D = torch.as_tensor(np.asarray(depth), dtype=torch.float32)
    P = torch.as_tensor(np.asarray(points), dtype=torch.float32)

    def views(T: torch.Tensor) -> torch.Tensor:  # (V, 4, 4) camera poses -> (V', 4, 4) view poses
        return T[owner] @ offset
    # Candidate frames, evenly spread: counting robot pixels in every frame of a long episode costs more
    # than the refinement itself and adds frames that look alike.
    cand = np.unique(np.linspace(0, Fn - 1, min(Fn, 3 * cfg.max_frames)).round().astype(int))
    with torch.no_grad():
        px = robot_pixels(P[cand], views(T0), K, D[:, cand], cfg)
        counts = np.zeros((len(owner), len(cand)), dtype=np.int64)
        np.add.at(counts, (px.cam.numpy(), px.frame.numpy()), 1)
    good = select_frames(counts, cfg.min_pixels)
    frames, counts = cand[good], counts[:, good]
    per_camera = np.zeros((V, counts.shape[1]), dtype=np.int64)
    np.add.at(per_camera, owner.numpy(), counts)
    counts = per_camera
    if len(frames) == 0:
        raise ValueError(f"depth: no frame has >= {cfg.min_pixels} valid robot pixels in every camera "
                         "(lower RefineConfig.min_pixels for small images); the robot is not visible or the "
                         "initial extrinsics are far off")
    if len(frames) > cfg.max_frames:
        pick = np.linspace(0, len(frames) - 1, cfg.max_frames).round().astype(int)
        frames, counts = frames[pick], counts[:, pick]
    P, D = P[frames], D[:, frames]
    if cfg.solver == "gauss_newton":
        T, history = _gauss_newton(T0, K, D, P, cfg, owner, offset)
        with torch.no_grad():
            after = float(reprojection_l1(robot_pixels(P, views(T), K, D, cfg)))
        return RefineResult(T.double().numpy(), frames, history, counts.sum(1).tolist(), history[0], after)
    if cfg.solver != "adam":
        raise ValueError(f"solver: expected 'gauss_newton' or 'adam', got {cfg.solver!r}")
    delta = torch.zeros(V, 6, dtype=torch.float32, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.iterations)
    history = []
    if cfg.visibility_every < 1:
        raise ValueError(f"visibility_every: must be >= 1, got {cfg.visibility_every}")
    for step in range(cfg.iterations):
        opt.zero_grad()
        T = views(apply_update(T0, delta, cfg))
        if step % cfg.visibility_every == 0:
            idx = visible_robot_points(P, T.detach(), K, D, cfg)
        loss = reprojection_l1(robot_pixels_at(P, T, K, D, idx, cfg))
        loss.backward()
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
    with torch.no_grad():
        T = apply_update(T0, delta, cfg)
        after = float(reprojection_l1(robot_pixels(P, views(T), K, D, cfg)))
    return RefineResult(T.double().numpy(), frames, history, counts.sum(1).tolist(), history[0] if history else
                        float("nan"), after)


def _truncated_l1(obs: torch.Tensor, z: torch.Tensor, ok: torch.Tensor, gate: float) -> float:
    """Mean over a fixed point set of |obs - z|, counting a point that is not ok (left the robot, crossed an
    edge) as `gate`: unlike the mean over the ok points, a step cannot lower it by dropping points."""
    return float(torch.where(ok, (obs - z).abs().clamp_max(gate), torch.full_like(z, gate)).mean())


def _gauss_newton(T0: torch.Tensor, K: torch.Tensor, D: torch.Tensor, P: torch.Tensor, cfg: RefineConfig,
                  owner: torch.Tensor | None = None,
                  offset: torch.Tensor | None = None) -> tuple[torch.Tensor, list[float]]:
    """Levenberg-Marquardt on the robot-depth L1, per camera (the cameras share no parameter). T0 (V, 4, 4);
    K (V', 3, 3) and D (V', F, H, W) per view, view j posed at T[owner[j]] @ offset[j] (see stereo_views;
    default: one view per camera); P (F, P, 3). Returns the refined (V, 4, 4) float32 camera poses and the
    mean L1 (m) before each step. A camera's step pools the points of all its views.

    Each step: the z-buffer under the current poses picks the supervising points; their residuals
    r = observed - predicted depth and Jacobians wrt a local 6-DoF update T exp(delta) (one backward pass:
    every point gets its own copy of its camera's update, so d r_k / d delta_k is row k of the gradient);
    IRLS weights w = 1 / max(|r|, eps) turn the L1 into weighted least squares; the damped normal equations
    (JᵀWJ + λ diag) delta = -JᵀWr give the step, kept only if that camera's L1 (same points) drops."""
    V = T0.shape[0]
    if owner is None or offset is None:
        owner, offset = stereo_views(V, None)
    T = T0.clone()
    lam = torch.full((V,), 1e-3, dtype=torch.float64)
    history = []
    for _ in range(cfg.gn_iterations):
        idx = visible_robot_points(P, T[owner] @ offset, K, D, cfg)
        view = idx[0]
        cam = owner[view]  # (K,) the camera whose update moves each point's view
        dk = torch.zeros(len(cam), 6, dtype=torch.float32, requires_grad=True)
        obs, z, ok, spread = _depth_at(P, apply_update(T[cam], dk, cfg) @ offset[view], K, D, idx, cfg)
        ok = ok & (spread < cfg.gn_tap_jump)  # a linear model of depth holds only on smooth surfaces
        r = torch.where(ok, obs - z, torch.zeros_like(z))
        r.sum().backward()
        J = dk.grad.double()  # (K, 6): row k = d r_k / d delta_k
        rd = r.detach().double()
        history.append(float((rd.abs().sum() / ok.sum().clamp_min(1)).item()))
        # truncated L1: a residual beyond the gate is a scene object hiding the robot (or the silhouette on
        # background), not misalignment, and gets no weight
        w = torch.where(ok & (rd.abs() < cfg.gate), 1.0 / rd.abs().clamp_min(cfg.irls_eps), torch.zeros_like(rd))
        moved = False
        for v in range(V):
            m = cam == v
            if not bool((ok & m).any()):
                continue
            Jv, rv, wv = J[m], rd[m], w[m]
            l1_now = _truncated_l1(obs.detach()[m], z.detach()[m], ok[m], cfg.gate)
            A = Jv.T @ (wv[:, None] * Jv)
            g = Jv.T @ (wv * rv)
            for _try in range(6):  # raise the damping until the step lowers this camera's L1
                step = -torch.linalg.solve(A + lam[v] * torch.diag(torch.diagonal(A)) + 1e-9 * torch.eye(6,
                                           dtype=A.dtype), g)
                Tv = apply_update(T[v : v + 1], step[None].float(), cfg)
                with torch.no_grad():
                    sel = tuple(i[m] for i in idx)
                    o2, z2, ok2, sp2 = _depth_at(P, Tv[0] @ offset[view[m]], K, D, sel, cfg)
                    ok2 &= sp2 < cfg.gn_tap_jump
                    l1_new = _truncated_l1(o2, z2, ok2, cfg.gate)
                if l1_new <= l1_now:
                    T[v] = Tv[0]
                    lam[v] = max(lam[v] / 3, 1e-7)
                    moved |= bool(step.abs().max() > 1e-3)  # 1e-3 units = 10 um / 0.001 deg
                    break
                lam[v] *= 10
        if not moved:
            break
    return T, history


def init_from_wrist_chain(T_E0_W: np.ndarray, T_E0_C: np.ndarray, T_B_G: np.ndarray, T_G_W: np.ndarray) -> np.ndarray:
    """A.5.2 initialisation from a multi-view pose estimator, in this project's camera -> base convention.

    T_E0_W: (F, 4, 4) wrist camera poses in the estimator frame E0 (camera -> E0); T_E0_C: (V, 4, 4) external
    camera poses in E0; T_B_G: (F, 4, 4) gripper mount poses in the base frame (FK); T_G_W: (4, 4) wrist camera
    mount (camera -> gripper). Returns (V, 4, 4) T_base_cam.

    The paper writes the same chain with base -> camera transforms: T_E0<-B = T_E0<-W_t T_W_t<-B, averaged over
    frames; T_Ci<-B = T_E0<-Ci^-1 T_E0<-B. Here T_B_E0 = T_B_G T_G_W T_E0_W^-1 per frame (averaged: mean
    translation, rotation by projecting the mean matrix onto SO(3)), then T_B_Ci = T_B_E0 T_E0_Ci.
    Note the estimator's translation scale must be metric (VGGT's is up to scale: rescale it first).
    """
    per = T_B_G @ T_G_W @ np.linalg.inv(T_E0_W)  # (F, 4, 4) estimates of T_B_E0
    T = np.eye(4)
    U, _, Vt = np.linalg.svd(per[:, :3, :3].mean(0))
    T[:3, :3] = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    T[:3, 3] = per[:, :3, 3].mean(0)
    return T[None] @ T_E0_C


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error in mm, rotation error in degrees) between two (4, 4) camera poses."""
    dt = np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) * 1000.0
    R = T_est[:3, :3].T @ T_true[:3, :3]
    ang = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
    return float(dt), float(ang)
