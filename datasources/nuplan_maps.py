"""nuPlan GPKG maps -> a local RoadGeometry, so world.sensors draws the BEV map target for OpenScene samples.

A map set is `<root>/nuplan-maps-v1.0.json` ({location: {"version": ...}}) plus `<root>/<location>/<version>/map.gpkg`.
The GeoPackages are read with pyogrio (GDAL's GeoPackage driver, into geopandas frames), as nuplan-devkit reads them
with geopandas: each vector layer in its own CRS, reprojected to the UTM system named by the `meta` layer's
`projectedCoordSystem` (the frame the logs' ego poses are in). GDAL handles the GeoPackage details (geometry blob
headers, empty and extended geometries, envelopes, the spatial reference table).

Layers used (nuplan-devkit's names): `lanes_polygons`, `gen_lane_connectors_scaled_width_polygons`,
`intersections`, `carpark_areas` -> drivable (NAVSIM's drivable area: roadblocks and their connectors' lanes,
intersections, car parks); `baseline_paths` -> centrelines; `boundaries` -> lane boundaries. Checked against
GeoPackages written by the same library with these layer names (no real nuPlan map could be downloaded here).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import shapely
import shapely.affinity
from shapely.geometry.base import BaseGeometry

from modelio.extras import require
from schemas.world_types import Lane, RoadGeometry

MAP_VERSION = "nuplan-maps-v1.0"
DRIVABLE_LAYERS = ("lanes_polygons", "gen_lane_connectors_scaled_width_polygons", "intersections", "carpark_areas")
CENTRELINE_LAYER = "baseline_paths"
BOUNDARY_LAYER = "boundaries"
META_LAYER = "meta"
ALIASES = {"las_vegas": "us-nv-las-vegas-strip"}


class MapError(ValueError):
    """A map set or GPKG file is not laid out as nuPlan's."""


class MapSet:
    """The map files of one nuPlan map set; `road_geometry(location, bbox)` cuts a local RoadGeometry."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        meta = self.root / f"{MAP_VERSION}.json"
        if not meta.is_file():
            raise MapError(f"{meta} not found: not a nuPlan map set")
        try:
            self.versions = {k: str(v["version"]) for k, v in json.loads(meta.read_text()).items()}
        except (ValueError, KeyError, TypeError, AttributeError):
            raise MapError(f"{meta}: expected {{location: {{version: ...}}}}") from None

    def path(self, location: str) -> Path:
        loc = ALIASES.get(location, location)
        if loc not in self.versions:
            raise MapError(f"map location {location!r} is not in {self.root / (MAP_VERSION + '.json')}")
        p = self.root / loc / self.versions[loc] / "map.gpkg"
        if not p.is_file():
            raise MapError(f"{p} not found")
        return p

    def road_geometry(self, location: str, bbox: tuple[float, float, float, float],
                      origin: tuple[float, float] = (0.0, 0.0)) -> RoadGeometry:
        """Drivable area, centrelines and boundaries inside `bbox` (UTM x0, y0, x1, y1), shifted by -origin."""
        layers = _load_map(str(self.path(location)))
        box = shapely.box(*bbox)

        def near(name: str) -> list[BaseGeometry]:
            tree, geoms = layers.get(name, (None, []))
            if tree is None:
                return []
            return [shapely.affinity.translate(geoms[i], -origin[0], -origin[1]) for i in tree.query(box)]

        polys = [g for name in DRIVABLE_LAYERS for g in near(name) if g.geom_type in ("Polygon", "MultiPolygon")]
        drivable = shapely.union_all(polys) if polys else shapely.Polygon()
        lanes = []
        for k, g in enumerate(near(CENTRELINE_LAYER)):
            for part in getattr(g, "geoms", [g]):
                if part.geom_type == "LineString" and len(part.coords) >= 2:
                    lanes.append(Lane(f"b{k}", np.asarray(part.coords, dtype=np.float64)[:, :2], 3.5))
        bounds = [np.asarray(p.coords, dtype=np.float64)[:, :2] for g in near(BOUNDARY_LAYER)
                  for p in getattr(g, "geoms", [g]) if p.geom_type == "LineString" and len(p.coords) >= 2]
        return RoadGeometry(lanes=lanes, drivable=drivable, boundaries=bounds)


@lru_cache(maxsize=4)  # the four nuPlan cities: logs of several cities interleave in a split
def _load_map(path: str) -> dict[str, tuple[shapely.STRtree | None, list[BaseGeometry]]]:
    """Every used layer of one GPKG in its projected (UTM) frame, with a spatial index; cached per process."""
    pyogrio = require("pyogrio", "navsim", "reading a nuPlan map")
    require("geopandas", "navsim", "reading a nuPlan map")

    try:
        present = {str(name) for name, _ in pyogrio.list_layers(path)}
    except Exception as exc:  # noqa: BLE001 - GDAL's DataSourceError and friends: one line naming the file
        raise MapError(f"{path}: not a readable GeoPackage ({str(exc).splitlines()[0][:160]})") from None
    if META_LAYER not in present:
        raise MapError(f"{path}: no `meta` layer (nuPlan's GPKGs name their UTM system there)")
    meta = pyogrio.read_dataframe(path, layer=META_LAYER, read_geometry=False)
    if not {"key", "value"} <= set(meta.columns):
        raise MapError(f"{path}: the meta layer needs key and value columns, has {', '.join(meta.columns)}")
    target = dict(zip(meta["key"].astype(str), meta["value"].astype(str), strict=True)).get("projectedCoordSystem")
    if not target:
        raise MapError(f"{path}: the meta layer has no projectedCoordSystem")
    out: dict[str, tuple[shapely.STRtree | None, list[BaseGeometry]]] = {}
    for layer in (*DRIVABLE_LAYERS, CENTRELINE_LAYER, BOUNDARY_LAYER):
        if layer not in present:
            continue
        frame = pyogrio.read_dataframe(path, layer=layer)
        if frame.crs is None:
            raise MapError(f"{path}: layer {layer} has no coordinate system")
        frame = frame[~(frame.geometry.isna() | frame.geometry.is_empty)]
        geoms = list(frame.to_crs(target).geometry)
        out[layer] = (shapely.STRtree(geoms) if geoms else None, geoms)
    return out
