"""Real photo -> depth pairs from the Brighton flight (`$TERRAINMESH_DATA/brighton`).

The 11 DJI photos carry GPS/IMU priors (metres and degrees off); the OpenDroneMap cloud
of the same flight is the geometry. For every photo this script

1. renders the cloud (z-buffered 2x2 point splats, its real colours) from the photo's
   prior pose, matches SIFT features of the photo against the rendering, lifts the
   rendering's matches to 3D with its depth and solves PnP with RANSAC (then LM on the
   inliers); three rounds, each rendering from the last pose;
2. calibrates the camera jointly over all photos (focal length, principal point, k1, k2)
   from the 2D-3D inliers (`cv2.calibrateCamera` from the EXIF focal length), then repeats
   step 1 on the undistorted photos with the calibrated camera;
3. undistorts the photo to a pinhole camera, crops the central 2200 x 2200 square (inside
   the undistorted rows) and resizes it to 512 x 512 (f = 512 / 2200 of the calibrated
   focal, principal point at the centre);
4. renders the cloud's depth into that camera (ground truth: 16-bit cm, 0 where no point
   lands or a farther point shows through a gap between nearer ones);
5. writes sparse keypoints at the photo's own SIFT features (where SfM would have them):
   `none` (the cloud's depth at the feature), `real` (features matched with the
   neighbouring photos and triangulated with the refined poses: real SfM points, real
   errors), `sfm` (the SensatUrban-fitted noise model of `terrainmesh_dataset::sparse`
   applied to `none`).

Each (split, noise) pair becomes one sequence in the TerrainMesh layout under
`--out` (default training/data/brighton-photos): `val-<noise>` holds the photos of the
south-west half of the flight (DJI_0027-0031), never trained on; `train-<noise>` the
north-east half. `report.json` records per photo the prior-to-refined pose change, the
PnP inliers and their reprojection error, and the keypoint error statistics. Nothing
here is committed: the frames are made from the shared data.

    training/.venv/bin/python training/brighton_photos.py
"""

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path

import cv2
import laspy
import numpy as np
from scipy import ndimage

FULL_W, FULL_H = 4000, 2250
WORK_SCALE = 0.25  # matching resolution: 1000 x 562
CROP = 2200  # the central square, inside the undistorted photo's valid rows
OUT_SIZE = 512
VAL_PHOTOS = {"DJI_0027", "DJI_0028", "DJI_0029", "DJI_0030", "DJI_0031"}
SPARSE_COUNT = 1000


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def load_cloud(path):
    f = laspy.read(path)
    xyz = np.stack([np.asarray(f.x), np.asarray(f.y), np.asarray(f.z)], axis=1)
    rgb = np.stack([np.asarray(f.red), np.asarray(f.green), np.asarray(f.blue)], axis=1)
    if rgb.max() > 255:
        rgb = rgb // 256
    return xyz, rgb.astype(np.uint8)


def prior_pose(row, origin):
    """camera_from_world (R, t) from the EXIF/XMP prior, centre at the GPS position. For
    these nadir photos the image's top points away from the gimbal yaw (degrees clockwise
    from north; checked by matching: the opposite reading is 180 degrees off)."""
    yaw = math.radians(float(row["gimbal_yaw_deg"]))
    pitch = math.radians(float(row["gimbal_pitch_deg"]))  # -90 = nadir
    heading = -np.array([math.sin(yaw), math.cos(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    # Forward axis tilted from the heading down by -pitch.
    z = math.cos(pitch) * heading + math.sin(pitch) * up
    x = np.cross(heading, up)  # image right: the heading's right-hand side
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    c = np.array([float(row["utm15n_e"]), float(row["utm15n_n"]), float(row["gps_alt_m"])]) - origin
    return r, -r @ c


def render(xyz, rgb, r, t, k, w, h):
    """Z-buffered 2x2 splats of the cloud: depth (m, 0 = none) and colour. `k` is
    [fx, fy, cx, cy] with pixel centres at +0.5 (the project's convention)."""
    pc = xyz @ r.T + t
    z = pc[:, 2]
    ok = z > 0.5
    pc, z, col = pc[ok], z[ok], rgb[ok]
    u = k[0] * pc[:, 0] / z + k[2] - 0.5
    v = k[1] * pc[:, 1] / z + k[3] - 0.5
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    idx, zz, cc = [], [], []
    for dv in (0, 1):
        for du in (0, 1):
            uu, vv = u0 + du, v0 + dv
            m = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            idx.append(vv[m] * w + uu[m])
            zz.append(z[m])
            cc.append(col[m])
    idx, zz, cc = np.concatenate(idx), np.concatenate(zz), np.concatenate(cc)
    order = np.argsort(zz, kind="stable")
    pix, first = np.unique(idx[order], return_index=True)
    chosen = order[first]
    depth = np.zeros(h * w, np.float64)
    color = np.zeros((h * w, 3), np.uint8)
    depth[pix] = zz[chosen]
    color[pix] = cc[chosen]
    depth = depth.reshape(h, w)
    # A farther point seen through a gap between nearer ones: drop it.
    d = np.where(depth > 0, depth, np.inf)
    near = ndimage.minimum_filter(d, size=5)
    leak = (depth > 0) & (depth > near * 1.03 + 0.5)
    depth[leak] = 0
    color = color.reshape(h, w, 3)
    color[leak] = 0
    return depth, color


def sift():
    return cv2.SIFT_create(nfeatures=6000)


def match(desc_a, desc_b, ratio=0.8):
    bf = cv2.BFMatcher(cv2.NORM_L2)
    out = []
    for m in bf.knnMatch(desc_a, desc_b, k=2):
        if len(m) == 2 and m[0].distance < ratio * m[1].distance:
            out.append(m[0])
    return out


def cv_k(k):
    return np.array([[k[0], 0, k[2] - 0.5], [0, k[1], k[3] - 0.5], [0, 0, 1]], np.float64)


def correspondences(gray, kps, desc, xyz, rgb, r, t, k, w, h):
    """2D (photo, OpenCV pixel convention) - 3D (world) pairs from matching the photo
    against the cloud rendered at (r, t)."""
    depth, color = render(xyz, rgb, r, t, k, w, h)
    rg = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    rk, rd = sift().detectAndCompute(rg, (depth > 0).astype(np.uint8) * 255)
    if rd is None or desc is None:
        return np.zeros((0, 2)), np.zeros((0, 3))
    ms = match(desc, rd)
    img_pts, obj_pts = [], []
    for m in ms:
        uc, vc = rk[m.trainIdx].pt
        iu, iv = int(round(uc)), int(round(vc))
        if not (0 <= iu < w and 0 <= iv < h) or depth[iv, iu] <= 0:
            continue
        zc = depth[iv, iu]
        # Continuous pixel (ours) = OpenCV + 0.5.
        xc = np.array([(uc + 0.5 - k[2]) / k[0] * zc, (vc + 0.5 - k[3]) / k[1] * zc, zc])
        obj_pts.append(r.T @ (xc - t))
        img_pts.append(kps[m.queryIdx].pt)
    return np.array(img_pts, np.float64).reshape(-1, 2), np.array(obj_pts, np.float64).reshape(-1, 3)


def solve_pnp(img_pts, obj_pts, k, dist, r, t):
    rvec, _ = cv2.Rodrigues(r)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj_pts, img_pts, cv_k(k), dist, rvec.copy(), t.reshape(3, 1).copy(),
        useExtrinsicGuess=True, iterationsCount=3000, reprojectionError=2.5, confidence=0.999,
    )
    if not ok or inl is None or len(inl) < 20:
        raise RuntimeError(f"PnP failed ({0 if inl is None else len(inl)} inliers of {len(img_pts)})")
    inl = inl[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(obj_pts[inl], img_pts[inl], cv_k(k), dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj_pts[inl], rvec, tvec, cv_k(k), dist)
    err = np.linalg.norm(proj[:, 0] - img_pts[inl], axis=1)
    return cv2.Rodrigues(rvec)[0], tvec[:, 0], inl, err


def rotation_deg(ra, rb):
    c = (np.trace(ra @ rb.T) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def centre(r, t):
    return -r.T @ t


def quat(rm):
    """(qx, qy, qz, qw) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1 + rm[0, 0] + rm[1, 1] + rm[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + rm[0, 0] - rm[1, 1] - rm[2, 2])) / 2, rm[2, 1] - rm[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - rm[0, 0] + rm[1, 1] - rm[2, 2])) / 2, rm[0, 2] - rm[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - rm[0, 0] - rm[1, 1] + rm[2, 2])) / 2, rm[1, 0] - rm[0, 1])
    return x, y, z, w


def sfm_noise(depth, rng):
    """`terrainmesh_dataset::sparse`'s `sfm` model: inlier sigma 8.4e-5 d^2, 22 % outliers
    off by 0.02 + 0.23 u^1.5 of the depth, too far with probability 0.9."""
    n = len(depth)
    err = rng.normal(0, 8.4e-5 * depth**2)
    out = rng.random(n) < 0.22
    mag = (0.02 + 0.23 * rng.random(n) ** 1.5) * depth
    sign = np.where(rng.random(n) < 0.9, 1.0, -1.0)
    err[out] = (sign * mag)[out]
    return depth + err


def write_png16(path, depth_m):
    v = np.clip(np.round(depth_m * 100), 0, 65535).astype(np.uint16)
    cv2.imwrite(str(path), v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    data = Path(os.environ.get("TERRAINMESH_DATA", "../shared/data"))
    ap.add_argument("--data", type=Path, default=data / "brighton")
    ap.add_argument("--out", type=Path, default=Path("training/data/brighton-photos"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--classes", type=Path, default=None,
                    help="TerrainMesh class per cloud point (.npy, the cloud's order), e.g. from "
                         "`terrainmesh dataset check-classes --las model.laz --out-npy F`: "
                         "also writes Semantics_5 label images rendered from them")
    a = ap.parse_args()
    t_start = time.time()
    xyz_utm, rgb = load_cloud(a.data / "model.laz")
    origin = np.floor(xyz_utm.min(axis=0))
    xyz = xyz_utm - origin
    log(f"cloud: {len(xyz)} points, origin {origin.tolist()} (UTM 15N, m)")
    point_classes = None
    if a.classes is not None:
        point_classes = np.load(a.classes)
        if point_classes.shape != (len(xyz),) or point_classes.max() > 4:
            raise SystemExit(f"{a.classes}: {point_classes.shape} class ids (0-4) for {len(xyz)} points")
        point_classes = np.repeat(point_classes.astype(np.uint8)[:, None], 3, axis=1)
    rows = list(csv.DictReader(open(a.data / "cameras_from_exif.csv")))
    w, h = int(FULL_W * WORK_SCALE), int(FULL_H * WORK_SCALE)
    f35 = float(rows[0]["focal35_mm"])
    f_full = f35 / 36.0 * FULL_W
    k = np.array([f_full * WORK_SCALE, f_full * WORK_SCALE, w / 2, h / 2])
    photos = {}
    for row in rows:
        name = Path(row["image"]).stem
        full = cv2.imread(str(a.data / "images" / row["image"]), cv2.IMREAD_COLOR)
        if full is None or full.shape[:2] != (FULL_H, FULL_W):
            raise SystemExit(f"{row['image']}: unreadable or not {FULL_W}x{FULL_H}")
        r0, t0 = prior_pose(row, origin)
        photos[name] = dict(row=row, full=full, prior=(r0, t0), pose=(r0, t0))

    def refine_all(k, rounds):
        corr = {}
        for name, p in photos.items():
            small = cv2.resize(p["full"], (w, h), interpolation=cv2.INTER_AREA)
            gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
            kps, desc = sift().detectAndCompute(gray, None)
            # The prior's yaw and the same turned by 180 degrees (the photos of the two
            # strips disagree on which way the gimbal yaw points); matching decides.
            r, t = p["pose"]
            c = centre(r, t)
            best = None
            for flip in (np.diag([1.0, 1.0, 1.0]), np.diag([-1.0, -1.0, 1.0])):
                rf = flip @ r
                ip, op = correspondences(gray, kps, desc, xyz, rgb, rf, -rf @ c, k, w, h)
                try:
                    rs, ts, inl, _ = solve_pnp(ip, op, k, np.zeros(5), rf, -rf @ c)
                except (RuntimeError, cv2.error):
                    continue
                log(f"    {name} flip {flip[0, 0]:+.0f}: {len(inl)}/{len(ip)} inliers, centre moved "
                    f"{np.linalg.norm(centre(rs, ts) - c):.1f} m")
                if np.linalg.norm(centre(rs, ts) - c) > 25:
                    continue
                if best is None or len(inl) > best[0]:
                    best = (len(inl), rs, ts)
            if best is None:
                raise SystemExit(f"{name}: no matches against the cloud from either yaw")
            r, t = best[1], best[2]
            for _ in range(rounds):
                ip, op = correspondences(gray, kps, desc, xyz, rgb, r, t, k, w, h)
                r, t, inl, err = solve_pnp(ip, op, k, np.zeros(5), r, t)
            p["pose"] = (r, t)
            p["pnp"] = dict(matches=int(len(ip)), inliers=int(len(inl)),
                            median_px=float(np.median(err)), rms_px=float(np.sqrt(np.mean(err**2))))
            corr[name] = (ip[inl], op[inl])
            log(f"  {name}: {len(inl)}/{len(ip)} inliers, median reprojection {np.median(err):.2f} px at {w} px")
        return corr

    log("round 1: prior intrinsics (EXIF 35 mm focal), no distortion")
    corr = refine_all(k, 3)
    # Joint calibration from the inliers, distorted pixel coordinates of the raw photos.
    obj = [corr[n][1].astype(np.float32) for n in photos]
    img = [corr[n][0].astype(np.float32) for n in photos]
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_ASPECT_RATIO
             | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3)
    rms, kcv, dist_cal, _, _ = cv2.calibrateCamera(obj, img, (w, h), cv_k(k), np.zeros(5), flags=flags)
    k_cal = np.array([kcv[0, 0], kcv[1, 1], kcv[0, 2] + 0.5, kcv[1, 2] + 0.5])
    log(f"calibrated: f {k_cal[0] / WORK_SCALE:.1f} px (EXIF {f_full:.1f}), c ({k_cal[2] / WORK_SCALE:.1f}, "
        f"{k_cal[3] / WORK_SCALE:.1f}), k1 {dist_cal.ravel()[0]:.4f} k2 {dist_cal.ravel()[1]:.4f}, rms {rms:.2f} px")
    # Undistorted working images use a centred pinhole camera with the calibrated focal.
    k_und = np.array([k_cal[0], k_cal[0], w / 2, h / 2])

    # Round 2 on undistorted photos: cv2.undistort maps the calibrated camera to k_und.
    for name, p in photos.items():
        small = cv2.resize(p["full"], (w, h), interpolation=cv2.INTER_AREA)
        und = cv2.undistort(small, kcv, dist_cal, None, cv_k(k_und))
        p["und_small"] = und
    log("round 2: calibrated camera, undistorted photos")
    for name, p in photos.items():
        gray = cv2.cvtColor(p["und_small"], cv2.COLOR_BGR2GRAY)
        kps, desc = sift().detectAndCompute(gray, None)
        r, t = p["pose"]
        for _ in range(2):
            ip, op = correspondences(gray, kps, desc, xyz, rgb, r, t, k_und, w, h)
            r, t, inl, err = solve_pnp(ip, op, k_und, np.zeros(5), r, t)
        p["pose"] = (r, t)
        p["kps"], p["desc"] = kps, desc
        r0, t0 = p["prior"]
        p["pnp"] = dict(matches=int(len(ip)), inliers=int(len(inl)),
                        median_px_1000=float(np.median(err)), rms_px_1000=float(np.sqrt(np.mean(err**2))),
                        median_px_512=float(np.median(err) * OUT_SIZE / (CROP * WORK_SCALE)),
                        prior_centre_shift_m=float(np.linalg.norm(centre(r, t) - centre(r0, t0))),
                        # Against the prior's yaw or the same turned by 180 degrees,
                        # whichever the matching chose (`yaw_flipped`).
                        prior_rotation_deg=float(min(rotation_deg(r, r0), rotation_deg(r, np.diag([-1.0, -1.0, 1.0]) @ r0))),
                        yaw_flipped=bool(rotation_deg(r, r0) > 90))
        log(f"  {name}: {len(inl)}/{len(ip)} inliers, median {np.median(err):.2f} px (1000 px wide), "
            f"prior off by {p['pnp']['prior_centre_shift_m']:.2f} m / {p['pnp']['prior_rotation_deg']:.2f} deg")

    # Output camera: the central square of the undistorted full-resolution photo.
    f512 = k_und[0] / WORK_SCALE * OUT_SIZE / CROP
    k512 = np.array([f512, f512, OUT_SIZE / 2, OUT_SIZE / 2])
    x0, y0 = (FULL_W - CROP) // 2, (FULL_H - CROP) // 2
    k_full = np.array([k_cal[0] / WORK_SCALE] * 2 + [k_cal[2] / WORK_SCALE, k_cal[3] / WORK_SCALE])
    kcv_full = cv_k(k_full)
    kund_full = cv_k(np.array([k_full[0], k_full[0], FULL_W / 2, FULL_H / 2]))

    # Real SfM points: match each photo with the others it overlaps and triangulate.
    names = list(photos)
    rng = np.random.default_rng(a.seed)
    report = dict(calibration=dict(f_px_full=float(k_full[0]), exif_f_px_full=float(f_full),
                                   cx_full=float(k_full[2]), cy_full=float(k_full[3]),
                                   k1=float(dist_cal.ravel()[0]), k2=float(dist_cal.ravel()[1]), rms_px_1000=float(rms)),
                  origin_utm15n=origin.tolist(), photos={})
    frames = {}
    for i, name in enumerate(names):
        p = photos[name]
        r, t = p["pose"]
        und = cv2.undistort(p["full"], kcv_full, dist_cal, None, kund_full)
        crop = cv2.resize(und[y0 : y0 + CROP, x0 : x0 + CROP], (OUT_SIZE, OUT_SIZE), interpolation=cv2.INTER_AREA)
        depth, _ = render(xyz, rgb, r, t, k512, OUT_SIZE, OUT_SIZE)
        labels = None
        if point_classes is not None:
            _, labels = render(xyz, point_classes, r, t, k512, OUT_SIZE, OUT_SIZE)
            labels = labels[:, :, 0]
        # The photo's own features (detected at 1024 px, as SfM would at full size).
        big = cv2.resize(und[y0 : y0 + CROP, x0 : x0 + CROP], (1024, 1024), interpolation=cv2.INTER_AREA)
        fk = sift().detect(cv2.cvtColor(big, cv2.COLOR_BGR2GRAY), None)
        fk = sorted(fk, key=lambda q: -q.response)
        pix, seen = [], set()
        for q in fk:
            c, rr = int((q.pt[0] + 0.5) / 2), int((q.pt[1] + 0.5) / 2)
            if (rr, c) in seen or not (0 <= c < OUT_SIZE and 0 <= rr < OUT_SIZE) or depth[rr, c] <= 0:
                continue
            seen.add((rr, c))
            pix.append((rr, c))
        pix = np.array(pix[:SPARSE_COUNT])
        d_true = depth[pix[:, 0], pix[:, 1]]
        # Triangulated points from every other photo sharing view with this one.
        tri = []
        gray_i = cv2.cvtColor(p["und_small"], cv2.COLOR_BGR2GRAY)
        ki, di = p["kps"], p["desc"]
        pi = cv_k(k_und) @ np.hstack([r, t[:, None]])
        for other in names:
            if other == name:
                continue
            q = photos[other]
            ro, to = q["pose"]
            if np.linalg.norm(centre(r, t) - centre(ro, to)) > 30:
                continue
            ms = match(di, q["desc"], 0.75)
            if len(ms) < 30:
                continue
            a_pts = np.array([ki[m.queryIdx].pt for m in ms], np.float64)
            b_pts = np.array([q["kps"][m.trainIdx].pt for m in ms], np.float64)
            _, emask = cv2.findFundamentalMat(a_pts, b_pts, cv2.FM_RANSAC, 1.5, 0.999)
            if emask is None:
                continue
            keep = emask[:, 0] > 0
            a_pts, b_pts = a_pts[keep], b_pts[keep]
            po = cv_k(k_und) @ np.hstack([ro, to[:, None]])
            xh = cv2.triangulatePoints(pi, po, a_pts.T, b_pts.T)
            xw = (xh[:3] / xh[3]).T
            ci, co = xw @ r.T + t, xw @ ro.T + to
            ok = (ci[:, 2] > 1) & (co[:, 2] > 1)
            for pts, cam, pm in ((a_pts, ci, pi), (b_pts, co, po)):
                pr = (pm @ np.hstack([xw, np.ones((len(xw), 1))]).T).T
                e = np.linalg.norm(pr[:, :2] / pr[:, 2:3] - pts, axis=1)
                ok &= e < 1.0
            ray_i = xw - centre(r, t)
            ray_o = xw - centre(ro, to)
            cosang = np.sum(ray_i * ray_o, 1) / (np.linalg.norm(ray_i, axis=1) * np.linalg.norm(ray_o, axis=1))
            ok &= cosang < math.cos(math.radians(3))
            tri.append(ci[ok])
        tri = np.concatenate(tri) if tri else np.zeros((0, 3))
        u = k512[0] * tri[:, 0] / tri[:, 2] + k512[2]
        v = k512[1] * tri[:, 1] / tri[:, 2] + k512[3]
        inside = (u >= 0) & (u < OUT_SIZE) & (v >= 0) & (v < OUT_SIZE)
        real = {}
        for uu, vv, zz in zip(u[inside], v[inside], tri[inside, 2]):
            key = (int(vv), int(uu))
            real.setdefault(key, zz)
        real_keys = list(real)
        if len(real_keys) > SPARSE_COUNT:
            sel = rng.choice(len(real_keys), SPARSE_COUNT, replace=False)
            real_keys = [real_keys[j] for j in sel]
        real_pix = np.array(real_keys).reshape(-1, 2)
        real_d = np.array([real[k_] for k_ in real_keys])
        gt_at = depth[real_pix[:, 0], real_pix[:, 1]] if len(real_pix) else np.zeros(0)
        has = gt_at > 0
        rel_err = np.abs(real_d[has] - gt_at[has])
        frames[name] = dict(rgb=crop, depth=depth, pix=pix, d_true=d_true,
                            real_pix=real_pix, real_d=real_d,
                            sfm_d=sfm_noise(d_true, rng), pose=(r, t), labels=labels)
        report["photos"][name] = dict(
            split="val" if name in VAL_PHOTOS else "train", **p["pnp"],
            gt_valid_fraction=float((depth > 0).mean()),
            median_depth_m=float(np.median(depth[depth > 0])),
            features=int(len(pix)), real_points=int(len(real_pix)),
            real_abs_err_m=dict(
                median=float(np.median(rel_err)) if len(rel_err) else None,
                p90=float(np.percentile(rel_err, 90)) if len(rel_err) else None,
                over_5m=float((rel_err > 5).mean()) if len(rel_err) else None))
        log(f"  {name}: GT {100 * (depth > 0).mean():.1f} % valid, {len(pix)} features, {len(real_pix)} real "
            f"SfM points (median |err| {report['photos'][name]['real_abs_err_m']['median']})")

    for split in ("train", "val"):
        for noise in ("none", "real", "sfm"):
            root = a.out / f"{split}-{noise}"
            for sub in ("Images", "Depths", f"Pcds_{SPARSE_COUNT}"):
                (root / sub).mkdir(parents=True, exist_ok=True)
            poses = []
            idx = 0
            for name, fr in frames.items():
                if (name in VAL_PHOTOS) != (split == "val"):
                    continue
                stem = f"{idx:04d}"
                cv2.imwrite(str(root / "Images" / f"{stem}.png"), fr["rgb"])
                write_png16(root / "Depths" / f"{stem}.png", fr["depth"])
                sparse = np.zeros((OUT_SIZE, OUT_SIZE))
                if noise == "real":
                    pix, d = fr["real_pix"], fr["real_d"]
                else:
                    pix, d = fr["pix"], (fr["d_true"] if noise == "none" else fr["sfm_d"])
                if len(pix):
                    sparse[pix[:, 0], pix[:, 1]] = np.maximum(d, 0.01)
                write_png16(root / f"Pcds_{SPARSE_COUNT}" / f"{stem}.png", sparse)
                if fr["labels"] is not None:
                    (root / "Semantics_5").mkdir(exist_ok=True)
                    cv2.imwrite(str(root / "Semantics_5" / f"{stem}.png"), fr["labels"])
                r, t = fr["pose"]
                rw = r.T
                cw = centre(r, t)
                qx, qy, qz, qw = quat(rw)
                poses.append(f"{idx} {cw[0]:.6f} {cw[1]:.6f} {cw[2]:.6f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}")
                idx += 1
            (root / "poses.txt").write_text("\n".join(poses) + "\n")
            info = dict(intrinsics=dict(fx=float(k512[0]), fy=float(k512[1]), cx=256.0, cy=256.0,
                                        width=OUT_SIZE, height=OUT_SIZE),
                        provenance=dict(source="brighton photos (real DJI photos, ODM cloud depth)",
                                        split=split, noise=noise, origin_utm15n=origin.tolist(),
                                        photos=[n for n in frames if (n in VAL_PHOTOS) == (split == "val")]))
            (root / "camera.json").write_text(json.dumps(info, indent=1))
    report["seconds"] = time.time() - t_start
    (a.out / "report.json").write_text(json.dumps(report, indent=1))
    log(f"wrote {a.out} in {report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
