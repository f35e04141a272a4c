#!/usr/bin/env python3
"""Checks a map's exports with independent tools (GDAL through rasterio, rio-cogeo,
pyproj/PROJ, trimesh), for tests/exports.rs:

    check_exports.py SUMMARY.json LOCAL.obj PROJECTED.ply DSM.tif POINTS.laz EPSG

SUMMARY.json is `GET /maps/{map}` (its geodetic origin), LOCAL.obj the map in its ENU
frame (`mesh.obj?crs=local`), PROJECTED.ply, DSM.tif and POINTS.laz the exports in EPSG.

1. The ENU vertices go to the globe by pyproj alone: ENU -> ECEF with the origin's
   east/north/up axes (the origin's ECEF from pyproj's EPSG:4979 -> EPSG:4978), then
   ECEF -> EPSG:4979 -> EPSG (heights kept: WGS84 ellipsoidal). The PLY, read by trimesh,
   must hold the same vertices and faces to 1 mm.
2. The LAZ, read by laspy (lazrs): its WKT CRS is EPSG (pyproj), and its points are the
   same vertices to 1 mm (its precision).
3. The DSM, read by rasterio: its CRS is EPSG, float32, nodata -9999, pixels square and
   north up, rio-cogeo calls it a valid COG. At up to 3000 sampled pixel centres the
   highest face of the pyproj-projected mesh above the centre must equal the pixel within
   1 cm; a pixel without a face above it must be nodata.

Prints one JSON line with the figures; exits 1 with the reasons when a check fails."""
import json
import sys

import numpy as np
import laspy
import rasterio
from pyproj import CRS
import trimesh
from pyproj import Transformer
from rio_cogeo.cogeo import cog_validate


def load_obj(path):
    v, f = [], []
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                v.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                f.append([int(x.split("/")[0]) - 1 for x in line.split()[1:4]])
    return np.array(v, dtype=np.float64), np.array(f, dtype=np.int64)


def enu_to_projected(enu, origin, epsg):
    lat, lon, h = origin["latitude_deg"], origin["longitude_deg"], origin["height_m"]
    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    ox, oy, oz = to_ecef.transform(lon, lat, h)
    sl, cl = np.sin(np.radians(lat)), np.cos(np.radians(lat))
    so, co = np.sin(np.radians(lon)), np.cos(np.radians(lon))
    east = np.array([-so, co, 0.0])
    north = np.array([-sl * co, -sl * so, cl])
    up = np.array([cl * co, cl * so, sl])
    ecef = enu[:, :1] * east + enu[:, 1:2] * north + enu[:, 2:3] * up + np.array([ox, oy, oz])
    to_geo = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
    glon, glat, gh = to_geo.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2])
    to_proj = Transformer.from_crs("EPSG:4979", f"EPSG:{epsg}", always_xy=True)
    e, n = to_proj.transform(glon, glat)[:2]
    return np.stack([e, n, gh], axis=1)


def highest_face(points_en, verts, faces):
    """Per point: the highest face plane above it (NaN where none)."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    keep = area2 != 0
    a, b, c, area2 = a[keep], b[keep], c[keep], area2[keep]
    lo = np.minimum(np.minimum(a, b), c)[:, :2]
    hi = np.maximum(np.maximum(a, b), c)[:, :2]
    out = np.full(len(points_en), np.nan)
    for i, (e, n) in enumerate(points_en):
        cand = np.nonzero((lo[:, 0] <= e) & (hi[:, 0] >= e) & (lo[:, 1] <= n) & (hi[:, 1] >= n))[0]
        if len(cand) == 0:
            continue
        A, B, C, d = a[cand], b[cand], c[cand], area2[cand]
        w0 = ((B[:, 0] - e) * (C[:, 1] - n) - (C[:, 0] - e) * (B[:, 1] - n)) / d
        w1 = ((C[:, 0] - e) * (A[:, 1] - n) - (A[:, 0] - e) * (C[:, 1] - n)) / d
        w2 = 1 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        if inside.any():
            z = w0 * A[:, 2] + w1 * B[:, 2] + w2 * C[:, 2]
            out[i] = z[inside].max()
    return out


def main(summary_path, obj_path, ply_path, tif_path, laz_path, epsg):
    epsg = int(epsg)
    failures = []
    with open(summary_path) as fh:
        summary = json.load(fh)
    origin = summary["geodetic_origin"]
    enu, faces = load_obj(obj_path)
    want = enu_to_projected(enu, origin, epsg)

    ply = trimesh.load(ply_path, process=False)
    ply_v = np.asarray(ply.vertices, dtype=np.float64)
    ply_f = np.asarray(ply.faces, dtype=np.int64)
    ply_err = float(np.abs(ply_v - want).max()) if ply_v.shape == want.shape else float("inf")
    if ply_v.shape != want.shape or not np.array_equal(ply_f, faces):
        failures.append(f"PLY has {ply_v.shape} vertices / {ply_f.shape} faces, the map {want.shape} / {faces.shape}")
    elif ply_err > 1e-3:
        failures.append(f"PLY vertices differ from pyproj's by up to {ply_err:.4f} m")

    las = laspy.read(laz_path)
    laz_crs = las.header.parse_crs()
    if laz_crs is None or CRS(laz_crs).to_epsg() != epsg:
        failures.append(f"LAZ CRS {laz_crs} is not EPSG:{epsg}")
    laz_xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    laz_err = float(np.abs(laz_xyz - want).max()) if laz_xyz.shape == want.shape else float("inf")
    if laz_err > 1e-3:
        failures.append(f"LAZ points ({laz_xyz.shape}) differ from pyproj's vertices by up to {laz_err:.4f} m")
    laz_classes = sorted(int(c) for c in np.unique(np.asarray(las.classification)))

    cog_ok, cog_errors, cog_warnings = cog_validate(tif_path, quiet=True)
    if not cog_ok:
        failures.append(f"not a valid COG: {cog_errors}")
    with rasterio.open(tif_path) as ds:
        if ds.crs is None or ds.crs.to_epsg() != epsg:
            failures.append(f"CRS {ds.crs} is not EPSG:{epsg}")
        if ds.dtypes[0] != "float32" or ds.nodata != -9999:
            failures.append(f"dtype {ds.dtypes[0]}, nodata {ds.nodata}")
        t = ds.transform
        if not (t.b == 0 and t.d == 0 and t.a > 0 and t.e == -t.a):
            failures.append(f"not square north-up pixels: {t}")
        band = ds.read(1)
        overviews = ds.overviews(1)
        rng = np.random.default_rng(7)
        rows = rng.integers(0, ds.height, 3000)
        cols = rng.integers(0, ds.width, 3000)
        centres = np.array([ds.xy(r, c) for r, c in zip(rows, cols)])
        values = band[rows, cols].astype(np.float64)
        cell = t.a
    truth = highest_face(centres, want, faces)
    valid = values != -9999
    covered = ~np.isnan(truth)
    both = valid & covered
    max_err = float(np.abs(values[both] - truth[both]).max()) if both.any() else float("nan")
    if both.sum() < 100:
        failures.append(f"only {both.sum()} sampled pixels have heights")
    if max_err > 0.01:
        failures.append(f"DSM heights differ from the mesh by up to {max_err:.4f} m")
    # A centre on a face's very edge may fall either way: only count clear misses.
    wrong_nodata = int((valid != covered).sum())
    if wrong_nodata > 3:
        failures.append(f"{wrong_nodata} sampled pixels disagree on nodata with the mesh")
    print(json.dumps({
        "epsg": epsg,
        "vertices": len(want),
        "faces": len(faces),
        "ply_max_error_m": ply_err,
        "laz_version": str(las.header.version),
        "laz_point_format": las.header.point_format.id,
        "laz_max_error_m": laz_err,
        "laz_classes": laz_classes,
        "dsm_size": [int(band.shape[1]), int(band.shape[0])],
        "dsm_cell_m": cell,
        "dsm_overviews": overviews,
        "cog_valid": cog_ok,
        "cog_warnings": cog_warnings,
        "sampled_pixels_with_height": int(both.sum()),
        "dsm_max_error_m": max_err,
        "nodata_disagreements": wrong_nodata,
    }))
    if failures:
        print("\n".join(failures), file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main(*sys.argv[1:7])
