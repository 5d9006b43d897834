"""Find the calibration sphere in a depth cloud: region of interest, RANSAC, least-squares refinement.

The target is a small sphere (radius ~20-30 mm) held by the gripper. A depth camera sees only its front cap,
so the fit is geometric (residual ``|p - c| - r``, which is unbiased for a cap up to ``sigma^2 / 2r``, about
0.04 mm at sigma = 1.4 mm and r = 25 mm) and, with the radius known, has only the three centre coordinates
free; an algebraic fit or a free radius trade the centre's depth against the radius on a cap.

    fit = fit_sphere(points_cam, radius=0.025, prior_center=predicted_cam, roi_radius=0.06)
    fit.center      # (3,) [m, camera frame]

Hypotheses (RANSAC):

* known radius: three points from within ``2 r`` of a random seed point give the circle through them; the two
  spheres of radius ``r`` through that circle lie either side of its plane and the one *behind* the points as
  seen from the camera (centre farther from the optical centre) is the one a camera can see the front of. A
  fourth point from the same neighbourhood must lie within the inlier band, or the hypothesis is dropped.
* free radius: the unique sphere through four such points.

Each hypothesis scores its inlier count ``#{ | |p - c| - r | <= threshold }`` (two radius counts of a k-d tree,
in C); the best-counted ones are re-scored with the truncated quadratic (MSAC) cost on all candidates, and
rejected when their inliers span a cap narrower than ``min_cap_angle_deg``, are flat (closer to a plane than to
the sphere: a ring on the table) or when points are seen *through* the
ball (behind its front surface along their own pixel ray: a sphere cutting the table leaves the disc inside the
ring behind it). The best is refined with :func:`scipy.optimize.least_squares` on its inliers, re-gathering the
inliers around the refined centre a few times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from t3dp_core.calibration.file import CalibrationError

__all__ = ["SphereFit", "SphereFitError", "SphereNotFoundError", "fit_sphere", "sphere_through_3", "sphere_through_4"]


class SphereFitError(CalibrationError):
    """The input to a sphere fit is malformed (shape, radius, options)."""


class SphereNotFoundError(SphereFitError):
    """No sphere with enough inliers was found in the cloud (message says what was searched and the best seen)."""


@dataclass(frozen=True)
class SphereFit:
    """A fitted sphere.

    ``center`` [m, frame of the input points, e.g. ``camera_depth_optical_frame``]; ``radius`` [m] (the known
    one when it was given); ``num_inliers`` points within the inlier band; ``rms_m`` [m] the RMS of
    ``|p - c| - r`` over them; ``cap_angle_deg`` the half-angle of the cap the inliers cover (90 = a full
    hemisphere); ``num_candidates`` points searched (after the region of interest); ``inlier_indices`` into the
    input array.
    """

    center: np.ndarray
    radius: float
    num_inliers: int
    rms_m: float
    cap_angle_deg: float
    num_candidates: int
    inlier_indices: np.ndarray


def sphere_through_3(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres (K, 3) of the spheres of ``radius`` through three points (K, 3 each), the one farther from the
    origin (the camera's optical centre), and a validity mask (K,) (False: collinear points or a circle wider
    than the sphere)."""
    a, b = p1 - p0, p2 - p0
    n = np.cross(a, b)
    nn = np.einsum("ij,ij->i", n, n)
    ok = nn > 1e-18
    nn_safe = np.where(ok, nn, 1.0)
    # Circumcentre of the triangle: p0 + (|a|^2 (b x n) + |b|^2 (n x a)) / (2 |n|^2).
    aa = np.einsum("ij,ij->i", a, a)[:, None]
    bb = np.einsum("ij,ij->i", b, b)[:, None]
    cc = p0 + (aa * np.cross(b, n) + bb * np.cross(n, a)) / (2.0 * nn_safe[:, None])
    rc2 = np.einsum("ij,ij->i", cc - p0, cc - p0)
    h2 = radius * radius - rc2
    ok &= h2 >= 0.0
    unit_n = n / np.sqrt(nn_safe)[:, None]
    # Choose the normal pointing away from the camera (along the viewing ray through the circle's centre).
    sign = np.where(np.einsum("ij,ij->i", unit_n, cc) >= 0.0, 1.0, -1.0)
    centres = cc + (sign * np.sqrt(np.maximum(h2, 0.0)))[:, None] * unit_n
    return centres, ok


def sphere_through_4(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres (K, 3), radii (K,) and a validity mask (K,) of the spheres through four points (K, 3 each);
    invalid where the points are (nearly) coplanar."""
    A = np.stack([p1 - p0, p2 - p0, p3 - p0], axis=1)  # (K, 3, 3)
    rhs = 0.5 * np.stack([np.einsum("ij,ij->i", q, q) - np.einsum("ij,ij->i", p0, p0) for q in (p1, p2, p3)], axis=1)
    det = np.linalg.det(A)
    scale = np.prod(np.linalg.norm(A, axis=2), axis=1) + 1e-30
    ok = np.abs(det) > 1e-6 * scale
    A_safe = np.where(ok[:, None, None], A, np.eye(3))
    centres = np.linalg.solve(A_safe, rhs[..., None])[..., 0]
    radii = np.linalg.norm(centres - p0, axis=1)
    return centres, radii, ok


def _cap_angle_deg(points: np.ndarray, center: np.ndarray) -> float:
    """Half-angle [deg] covering 90 % of the inliers' directions from the centre around their mean direction."""
    d = points - center
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    mean = d.mean(axis=0)
    norm = float(np.linalg.norm(mean))
    if norm < 1e-9:
        return 180.0
    cosines = np.clip(d @ (mean / norm), -1.0, 1.0)
    return float(np.degrees(np.arccos(np.quantile(cosines, 0.1))))


def _valid_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise SphereFitError(f"points must be an (N, 3) array [m], got shape {pts.shape}")
    return pts


def fit_sphere(
    points: np.ndarray,
    *,
    radius: float | None,
    prior_center: np.ndarray | None = None,
    roi_radius: float = 0.06,
    inlier_threshold_mm: float = 3.0,
    min_inliers: int = 80,
    min_cap_angle_deg: float = 30.0,
    max_see_through: float = 0.2,
    min_curvature_ratio: float = 1.5,
    radius_range: tuple[float, float] = (0.005, 0.06),
    iterations: int | None = None,
    max_search_points: int = 60_000,
    refine_rounds: int = 3,
    seed: int = 0,
) -> SphereFit:
    """Fit the calibration sphere in ``points``.

    Args:
        points: (N, 3) points [m] in the camera's optical frame (z forward; the origin is the optical centre,
            which decides which of two known-radius spheres is the visible one). NaN, inf and z <= 0 ("no depth")
            are ignored.
        radius: known sphere radius [m], or ``None`` to fit it too (less accurate on a cap; kept within
            ``radius_range`` [m]; hypotheses are then sampled within ``radius_range[1]`` of a seed).
        prior_center: (3,) predicted centre [m, same frame] (e.g. forward kinematics through a rough
            extrinsic); only points within ``roi_radius`` [m] of it are searched. ``None``: the whole cloud (slower,
            and the largest sphere-like cluster wins).
        inlier_threshold_mm: half-width of the inlier band around the sphere surface [mm]; about 2.5 sigma of the
            depth noise at the target's distance (D435i at 0.6 m: sigma ~ 1.4 mm).
        min_inliers: fewer inliers than this raises :class:`SphereNotFoundError`.
        min_cap_angle_deg: inliers must cover a cap at least this wide (half-angle [deg]); rejects spheres that
            merely graze a plane.
        min_curvature_ratio: reject a hypothesis whose inliers lie closer to a plane (RMS) than this many times
            their RMS distance from the sphere: the ring where a sphere cuts the table is flat, a cap is not
            (a 40 degree cap of a 25 mm ball still has a ratio of about 1.8 at 1.4 mm noise).
        max_see_through: reject a hypothesis when more than this fraction (of its inlier count) of the points
            lie behind its front surface along their pixel rays: a solid ball hides what is behind it, so such
            a "sphere" is a ring on a plane or part of a larger shape.
        iterations: RANSAC hypotheses; default 1000 with a prior, 5000 without.
        max_search_points: hypotheses are drawn from a random subset of at most this many candidates (the
            final inliers and the refinement use all of them).
        refine_rounds: least-squares refinements, each on the inliers re-gathered around the previous centre.
        seed: seed of the random sampling (the same input and seed give the same fit).

    Returns:
        :class:`SphereFit`.

    Raises:
        SphereFitError: malformed points or options.
        SphereNotFoundError: no hypothesis with ``min_inliers`` inliers that passes the cap-width, flatness and
            see-through checks.
    """
    pts_all = _valid_points(points)
    if radius is not None and not (np.isfinite(radius) and radius > 0):
        raise SphereFitError(f"radius must be a positive number of metres or None, got {radius!r}")
    if not (inlier_threshold_mm > 0 and roi_radius > 0 and min_inliers >= 4 and refine_rounds >= 1):
        raise SphereFitError("need inlier_threshold_mm > 0, roi_radius > 0, min_inliers >= 4 and refine_rounds >= 1")
    thr = inlier_threshold_mm / 1000.0
    valid = np.all(np.isfinite(pts_all), axis=1) & (pts_all[:, 2] > 0.0)
    if prior_center is not None:
        pc = np.asarray(prior_center, dtype=np.float64).reshape(-1)
        if pc.shape != (3,) or not np.all(np.isfinite(pc)):
            raise SphereFitError(f"prior_center must be a finite (3,) point [m], got {prior_center!r}")
        valid &= np.einsum("ij,ij->i", pts_all - pc, pts_all - pc) <= roi_radius**2
        where = f"within {roi_radius * 1000:.0f} mm of the predicted centre {np.round(pc, 3).tolist()} m"
    else:
        where = "in the whole cloud (no prior centre)"
    index = np.flatnonzero(valid)
    cand = pts_all[index]
    want = f"sphere of radius {radius * 1000:.1f} mm" if radius is not None else "sphere"
    if cand.shape[0] < min_inliers:
        raise SphereNotFoundError(f"found no {want}: only {cand.shape[0]} valid points {where} (need >= {min_inliers} inliers)")

    rng = np.random.default_rng(seed)
    n_iter = int(iterations if iterations is not None else (1000 if prior_center is not None else 5000))
    search = cand if cand.shape[0] <= max_search_points else cand[rng.choice(cand.shape[0], max_search_points, replace=False)]
    tree = cKDTree(search)
    r_sample = 2.0 * radius if radius is not None else float(radius_range[1])

    # Hypotheses in batches, stopping once enough have been drawn for the best inlier ratio seen (adaptive RANSAC,
    # 99.9 % confidence of one all-inlier sample). A seed plus three distinct neighbours within 2 r: with a known
    # radius the seed and two of them define the sphere and the third must agree; a free radius uses all four.
    centres_list: list[np.ndarray] = []
    radii_list: list[np.ndarray] = []
    scores_list: list[np.ndarray] = []
    drawn, needed, best_score = 0, n_iter, 0
    while drawn < min(n_iter, needed):
        batch = min(_BATCH, n_iter - drawn)
        drawn += batch
        c_b, r_b = _hypotheses(search, tree, rng, batch, radius=radius, r_sample=r_sample, thr=thr, radius_range=radius_range)
        if c_b.shape[0] == 0:
            continue
        outer = np.asarray(tree.query_ball_point(c_b, r_b + thr, return_length=True))
        inner = np.asarray(tree.query_ball_point(c_b, np.maximum(r_b - thr, 0.0), return_length=True))
        s_b = outer - inner  # points in the band | |p - c| - r | <= thr
        centres_list.append(c_b), radii_list.append(r_b), scores_list.append(s_b)
        best_score = max(best_score, int(s_b.max()))
        w = min(best_score / search.shape[0], 0.999)
        needed = int(np.ceil(np.log(1e-3) / np.log1p(-(w**4)))) if w > 0 else n_iter
    if not centres_list:
        raise SphereNotFoundError(f"found no {want} {where}: no consistent hypothesis among {drawn} samples "
                                  f"({cand.shape[0]} points)")
    centres, radii, scores = np.concatenate(centres_list), np.concatenate(radii_list), np.concatenate(scores_list)
    order = np.argsort(-scores, kind="stable")

    full_tree = cKDTree(cand)
    cand_dist = np.linalg.norm(cand, axis=1)
    cand_dirs = cand / cand_dist[:, None]
    # The best-counted hypotheses, re-scored on all candidates with the truncated quadratic (MSAC) cost, which
    # prefers a tight fit over a loose one with as many band points (a smaller sphere nested in a bigger cap).
    best: tuple[float, int, np.ndarray, float, np.ndarray] | None = None  # (msac, count, centre, radius, inliers)
    best_count_seen = 0
    for k in order[:_RESCORE]:
        if scores[k] < 4:
            break
        c, r = centres[k], float(radii[k])
        inl, res = _band(full_tree, cand, c, r, thr)
        best_count_seen = max(best_count_seen, int(inl.size))
        if inl.size < 4 or _cap_angle_deg(cand[inl], c) < min_cap_angle_deg:
            continue
        if _plane_rms(cand[inl]) < min_curvature_ratio * float(np.sqrt(np.mean(res**2))):
            continue  # the inliers are (nearly) coplanar: a ring where a sphere cuts a plane
        if _see_through(cand, cand_dist, cand_dirs, c, r, thr) > max_see_through * inl.size:
            continue
        msac = float(np.sum(1.0 - (res / thr) ** 2))
        if best is None or msac > best[0]:
            best = (msac, int(inl.size), c, r, inl)
    if best is None or best[1] < min_inliers:
        seen = best[1] if best is not None else best_count_seen
        raise SphereNotFoundError(
            f"found no {want} with >= {min_inliers} inliers within {inlier_threshold_mm:g} mm among {cand.shape[0]} points "
            f"{where} (best accepted hypothesis: {seen} inliers; largest band seen: {best_count_seen} points, flat or "
            f"see-through ones rejected); is the target in view and the prior right?"
        )

    _, _, c, r, inl = best
    for _ in range(refine_rounds):
        c, r = _refine(cand[inl], c, r, known=radius is not None)
        new, _ = _band(full_tree, cand, c, r, thr)
        if new.size < 4:
            break
        same = new.size == inl.size and np.array_equal(new, inl)
        inl = new
        if same:
            break
    if inl.size < min_inliers:
        raise SphereNotFoundError(
            f"found no {want}: the refined sphere keeps only {inl.size} inliers (< {min_inliers}) {where}"
        )
    resid = np.linalg.norm(cand[inl] - c, axis=1) - r
    cap = _cap_angle_deg(cand[inl], c)
    return SphereFit(
        center=c.copy(),
        radius=float(r),
        num_inliers=int(inl.size),
        rms_m=float(np.sqrt(np.mean(resid**2))),
        cap_angle_deg=cap,
        num_candidates=int(cand.shape[0]),
        inlier_indices=index[inl],
    )


_BATCH = 128
#: How many of the best-counted hypotheses are re-scored (MSAC) on all candidates.
_RESCORE = 40


def _hypotheses(search: np.ndarray, tree: cKDTree, rng: np.random.Generator, n: int, *, radius: float | None,
                r_sample: float, thr: float, radius_range: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n`` sphere hypotheses (centres (K, 3), radii (K,)) from seeds and their neighbours."""
    seeds = rng.integers(search.shape[0], size=n)
    samples = np.full((n, 4), -1, dtype=np.int64)
    for k, (s, neigh) in enumerate(zip(seeds, tree.query_ball_point(search[seeds], r_sample))):
        others = np.asarray(neigh, dtype=np.int64)
        others = others[others != s]
        if others.size < 3:
            continue
        samples[k, 0] = s
        samples[k, 1:] = others[rng.choice(others.size, 3, replace=False)]
    samples = samples[samples[:, 0] >= 0]
    p0, p1, p2, p3 = (search[samples[:, j]] for j in range(4))
    if radius is not None:
        centres, ok = sphere_through_3(p0, p1, p2, radius)
        radii = np.full(centres.shape[0], float(radius))
        ok &= np.abs(np.linalg.norm(p3 - centres, axis=1) - radius) <= thr
    else:
        centres, radii, ok = sphere_through_4(p0, p1, p2, p3)
        ok &= (radii >= radius_range[0]) & (radii <= radius_range[1])
    return centres[ok], radii[ok]


def _plane_rms(pts: np.ndarray) -> float:
    """RMS distance [m] of ``pts`` from their least-squares plane."""
    return float(np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)[-1] / np.sqrt(pts.shape[0]))


def _see_through(pts: np.ndarray, dist: np.ndarray, dirs: np.ndarray, center: np.ndarray, radius: float, thr: float) -> int:
    """How many points lie more than ``3 thr`` behind the front surface of the hypothesised ball along their own
    pixel ray (rays from the optical centre at the origin that pass through it by more than ``thr``; the margin
    keeps the noise tail of the ball's own points out of the count): a solid
    ball hides them, so a real one has (almost) none. A sphere fitted to a plane (the table around a ring) has
    the disc inside the ring behind it."""
    b = dirs @ center
    disc = b * b - (float(center @ center) - radius * radius)
    half_chord = np.sqrt(np.maximum(disc, 0.0))
    through = half_chord > thr
    return int(np.count_nonzero(through & (dist > b - half_chord + 3.0 * thr)))


def _band(tree: cKDTree, pts: np.ndarray, center: np.ndarray, radius: float, thr: float) -> tuple[np.ndarray, np.ndarray]:
    """Sorted indices of ``pts`` with | |p - c| - r | <= thr, and those residuals |p - c| - r [m]."""
    near = np.sort(np.asarray(tree.query_ball_point(center, radius + thr), dtype=np.int64))
    res = np.linalg.norm(pts[near] - center, axis=1) - radius
    keep = np.abs(res) <= thr
    return near[keep], res[keep]


def _refine(pts: np.ndarray, center: np.ndarray, radius: float, *, known: bool) -> tuple[np.ndarray, float]:
    """Geometric least squares: minimise sum (|p - c| - r)^2 over c (and r when not ``known``)."""
    if known:
        res = least_squares(lambda c: np.linalg.norm(pts - c, axis=1) - radius, center, method="lm")
        return res.x, radius
    res = least_squares(lambda x: np.linalg.norm(pts - x[:3], axis=1) - x[3], np.r_[center, radius], method="lm")
    return res.x[:3], float(abs(res.x[3]))
