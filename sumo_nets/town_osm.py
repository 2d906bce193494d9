"""A small made-up town in OpenStreetMap's XML, the fixture for ``risk-plugin factory --osm``.

No map was downloaded: the streets are written here, in metres around a point in Berlin, and turned
into OSM's nodes (lat/lon) and tagged ways, so that SUMO's ``netconvert --osm-files`` imports them as
it imports a real extract: a primary road with bicycle lanes and sidewalks, a secondary crossing it at
a traffic signal, residential streets (one of them one-way), a cycleway and a footway. About
600 m x 500 m, small enough for a test, with what a real city brings (signals, bicycles, pedestrians,
several road types). ``python -m sumo_nets.town_osm`` rewrites ``sumo_nets/town.osm``; a test checks
that the shipped file is what this writes.
"""
from __future__ import annotations

import math
from pathlib import Path

TOWN_OSM = Path(__file__).with_name("town.osm")
ORIGIN_LAT, ORIGIN_LON = 52.5163, 13.3777  # the point the metres are measured from
M_PER_DEG_LAT = 111_320.0

Point = tuple[int, int]

# (tags, the way's points in metres, west-east x and south-north y)
STREETS: tuple[tuple[dict[str, str], tuple[Point, ...]], ...] = (
    ({"highway": "primary", "name": "Hauptstrasse", "lanes": "4", "maxspeed": "50", "cycleway": "lane",
      "sidewalk": "both"},
     ((-300, 0), (-200, 0), (-100, 0), (0, 0), (100, 0), (200, 0), (300, 0))),
    ({"highway": "secondary", "name": "Kreuzweg", "lanes": "2", "maxspeed": "50", "sidewalk": "both"},
     ((0, -250), (0, -150), (0, -60), (0, 0), (0, 150), (0, 250))),
    ({"highway": "residential", "name": "Westgasse", "maxspeed": "30"},
     ((-200, -200), (-200, -150), (-200, -60), (-200, 0), (-200, 150), (-200, 200))),
    ({"highway": "residential", "name": "Ostgasse", "maxspeed": "30"},
     ((200, -200), (200, -150), (200, 0), (200, 150), (200, 200))),
    ({"highway": "residential", "name": "Parkstrasse", "maxspeed": "30", "sidewalk": "both"},
     ((-200, 150), (-100, 150), (0, 150), (200, 150))),
    ({"highway": "residential", "name": "Einbahnstrasse", "maxspeed": "30", "oneway": "yes"},
     ((200, -150), (0, -150), (-200, -150))),
    ({"highway": "cycleway", "name": "Radweg"}, ((-200, -60), (-100, -60), (0, -60))),
    ({"highway": "footway", "name": "Parkweg"}, ((-100, 0), (-100, 75), (-100, 150))),
)
SIGNALS: tuple[Point, ...] = ((0, 0), (0, 150))  # traffic_signals nodes
CROSSINGS: tuple[Point, ...] = ((-100, 0),)  # the footway crosses the primary here


def _lat_lon(p: Point) -> tuple[float, float]:
    lat = ORIGIN_LAT + p[1] / M_PER_DEG_LAT
    lon = ORIGIN_LON + p[0] / (M_PER_DEG_LAT * math.cos(math.radians(ORIGIN_LAT)))
    return lat, lon


def town_osm_xml() -> str:
    """The town as an OSM XML document (the same bytes every call)."""
    ids: dict[Point, int] = {}
    for _, points in STREETS:
        for p in points:
            ids.setdefault(p, len(ids) + 1)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             '<osm version="0.6" generator="risk-plugin sumo_nets/town_osm.py">']
    for p, nid in ids.items():
        lat, lon = _lat_lon(p)
        tag = ("highway", "traffic_signals") if p in SIGNALS else ("highway", "crossing") if p in CROSSINGS else None
        head = f'  <node id="{nid}" version="1" visible="true" lat="{lat:.7f}" lon="{lon:.7f}"'
        lines.append(head + (f'>\n    <tag k="{tag[0]}" v="{tag[1]}"/>\n  </node>' if tag else "/>"))
    for k, (tags, points) in enumerate(STREETS):
        lines.append(f'  <way id="{1000 + k}" version="1" visible="true">')
        lines += [f'    <nd ref="{ids[p]}"/>' for p in points]
        lines += [f'    <tag k="{key}" v="{value}"/>' for key, value in tags.items()]
        lines.append("  </way>")
    lines.append("</osm>")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    TOWN_OSM.write_text(town_osm_xml())
    print(TOWN_OSM)
