#!/usr/bin/env python3
"""Checks that `demo --las` put the map where its LiDAR is, for tests/lidar_flights.rs:

    check_placement.py DSM.tif LIDAR.laz EPSG_OF_LIDAR EPSG_OF_DSM_DATUM

The LiDAR's points go to the DSM's projected CRS by pyproj alone (EPSG_OF_LIDAR ->
EPSG_OF_DSM_DATUM: the same UTM zone on the LiDAR's own datum, so no datum shift enters;
feet become metres) and are gridded on the DSM's pixels (highest point per pixel). The
map's DSM (a reconstruction, about a metre off in height) must agree best as placed: its
90th percentile height difference must be lower than with the LiDAR turned by +-1.5
degrees about its centre or shifted 3 m in any direction (a map placed by the wrong
origin or without turning grid north to true north would fit one of those better).
Prints one JSON line; exits 1 when a check fails."""
import json
import sys

import laspy
import numpy as np
import rasterio
from pyproj import CRS, Transformer


def main(tif, laz, lidar_epsg, dsm_epsg):
    las = laspy.read(laz)
    to_m = CRS(f"EPSG:{lidar_epsg}").axis_info[0].unit_conversion_factor
    t = Transformer.from_crs(int(lidar_epsg), int(dsm_epsg), always_xy=True)
    e, n = t.transform(np.asarray(las.x), np.asarray(las.y))
    z = np.asarray(las.z) * to_m
    with rasterio.open(tif) as ds:
        band = ds.read(1)
        west, north, cell = ds.transform.c, ds.transform.f, ds.transform.a

    def p90(e, n):
        col = np.floor((e - west) / cell).astype(int)
        row = np.floor((north - n) / cell).astype(int)
        ok = (col >= 0) & (col < band.shape[1]) & (row >= 0) & (row < band.shape[0])
        d = np.full(band.shape, -np.inf)
        np.maximum.at(d, (row[ok], col[ok]), z[ok])
        m = (band != -9999) & np.isfinite(d)
        return float(np.percentile(np.abs(band[m] - d[m]), 90)), int(m.sum())

    placed, pixels = p90(e, n)
    cx, cy = e.mean(), n.mean()
    others = {}
    for deg in (-1.5, 1.5):
        a = np.radians(deg)
        others[f"turned {deg:+} deg"] = p90(cx + np.cos(a) * (e - cx) - np.sin(a) * (n - cy),
                                            cy + np.sin(a) * (e - cx) + np.cos(a) * (n - cy))[0]
    for dx, dy in ((3, 0), (-3, 0), (0, 3), (0, -3)):
        others[f"shifted {dx},{dy} m"] = p90(e + dx, n + dy)[0]
    print(json.dumps({"p90_as_placed_m": placed, "pixels": pixels, "p90_perturbed_m": others}))
    worse = [k for k, v in others.items() if v <= placed]
    if pixels < 1000 or worse:
        print(f"the map fits the LiDAR no better as placed ({placed:.2f} m) than {worse}; {pixels} pixels",
              file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    main(*sys.argv[1:5])
