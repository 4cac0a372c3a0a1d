"""The graph folder is GeoParquet that geopandas reads as it is (issue 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mapfeat.cli import main

TINY = Path(__file__).resolve().parents[1] / "mapfeat" / "data" / "tiny_town.osm"


def test_geopandas_reads_edges_and_nodes(tmp_path, capsys):
    gpd = pytest.importorskip("geopandas", reason="geopandas is in the dev extra")
    assert main(["graph", "--osm", str(TINY), "--out", str(tmp_path / "g")]) == 0
    edges = gpd.read_parquet(tmp_path / "g" / "edges.parquet")
    nodes = gpd.read_parquet(tmp_path / "g" / "nodes.parquet")
    assert edges.crs.to_epsg() == 4326 and nodes.crs.to_epsg() == 4326
    assert set(edges.geometry.geom_type) == {"LineString"}
    assert set(nodes.geometry.geom_type) == {"Point"}
    assert set(edges["u"]) | set(edges["v"]) <= set(nodes["node_id"])
    # length_m (geodesic) against geopandas' own metric length in UTM
    utm = edges.to_crs(edges.estimate_utm_crs()).length.to_numpy()
    np.testing.assert_allclose(utm, edges["length_m"].to_numpy(), rtol=2e-3, atol=0.2)
