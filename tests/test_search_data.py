"""The market generator and loaders of Chapter 4 (data/search.py)."""

import copy
import json
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from spatialzoo.data import search as ds


@pytest.fixture(scope="module")
def markets():
    return ds.load_markets(None)


def test_catalogue_sizes():
    assert len(ds.PRODUCTS) == 181
    assert sum(p[4] for p in ds.PRODUCTS) == 141
    assert len(ds.CATEGORIES) == 20
    assert len({p[0] for p in ds.PRODUCTS}) == 181


def test_shipped_markets_are_the_generator_with_fixed_seeds(markets):
    for m, seed in zip(markets, (11, 12, 13, 14)):
        regenerated = ds.generate_market(seed, m.name)
        assert json.dumps(regenerated.to_json()) == json.dumps(m.to_json())


def test_write_default_markets_regenerates_the_shipped_files(tmp_path):
    """The recipe of data/default/search_README.md gives the shipped files byte for byte."""
    shipped = Path(ds.__file__).parent / "default"
    paths = ds.write_default_markets(tmp_path)
    assert [p.name for p in paths] == [f"search_market_{n}.json" for n in "ABCD"]
    for p in paths:
        assert p.read_bytes() == (shipped / p.name).read_bytes()


def test_markets_differ_and_follow_layout_rules(markets):
    sizes = {m.size for m in markets}
    assert len(sizes) == 4
    for m in markets:
        core = {p[0] for p in ds.PRODUCTS if p[4]}
        assert core <= set(m.product_names)
        assert nx.is_strongly_connected(m.graph)
        # grocery (fruit & vegetables) is closer to the entrance than the freezers, the exit closer to drinks
        en = m.node_xy[m.landmarks["entrance"]]
        ex = m.node_xy[m.landmarks["exit"]]
        types = np.asarray(m.shelf_type)
        d_en = np.linalg.norm(m.shelf_xy - en, axis=1)
        assert d_en[types == "grocery"].mean() < d_en[types == "freezer"].mean()
        beer = m.shelf_xy[m.shelves_of_product["beer"]]
        flour = m.shelf_xy[m.shelves_of_product["flour"]]
        assert np.linalg.norm(beer - ex, axis=1).mean() < np.linalg.norm(flour - ex, axis=1).mean()
        # every product sits in a shelf of its usual type; every shelf is 1 m and has an access node nearby
        for p in m.products:
            assert {m.shelf_type[s] for s in m.shelves_of_product[p.name]} == {p.shelf_type}
        assert np.linalg.norm(m.shelf_xy - m.node_xy[m.shelf_access], axis=1).max() < 2.6
        # walls are lined with shelves: the cooling shelves sit along a wall
        wall = (m.shelf_xy[:, 0] < 1) | (m.shelf_xy[:, 0] > m.size[0] - 1) | (m.shelf_xy[:, 1] > m.size[1] - 1.5)
        assert wall[types == "cooling"].all()


def test_visibility_short_range_products_long_range_structure(markets):
    m = markets[0]
    for v, shelves in enumerate(m.node_visible_shelves):
        far = np.linalg.norm(m.shelf_xy[shelves] - m.node_xy[v], axis=1) > ds.PRODUCT_RANGE
        assert set(shelves[far]) <= set(np.flatnonzero(m.shelf_access == v))
    longer = 0
    for (short, long) in m.edge_visible_shelves.values():
        assert set(short) <= set(long)
        longer += len(long) > len(short)
    assert longer > len(m.edges) / 2
    # a shelf behind a gondola is not in line of sight
    g = m.shelf_polygons[10].centroid
    assert not m.line_of_sight((g.x - 3.0, g.y), (g.x + 3.0, g.y))


@pytest.fixture()
def raw(markets):
    return copy.deepcopy(markets[0].to_json())


def test_refuses_disconnected_graph(raw):
    node = raw["landmarks"]["entrance"]
    raw["edges"] = [e for e in raw["edges"] if node not in e]
    with pytest.raises(ValueError, match="edges: the navigation graph is disconnected"):
        ds.market_from_json(raw)


def test_refuses_unknown_category(raw):
    raw["products"][3]["category"] = "spaceships"
    with pytest.raises(ValueError, match=r"products\[3\]\.category: unknown category 'spaceships'"):
        ds.market_from_json(raw)


def test_refuses_shelf_without_access_node(raw):
    del raw["shelves"][5]["access"]
    with pytest.raises(ValueError, match=r"shelves\[5\]\.access: shelf without access node"):
        ds.market_from_json(raw)


def test_refuses_other_bad_fields(raw):
    bad = copy.deepcopy(raw)
    bad["shelves"][0]["products"] = ["unobtainium"]
    with pytest.raises(ValueError, match=r"shelves\[0\]\.products: unknown product 'unobtainium'"):
        ds.market_from_json(bad)
    bad = copy.deepcopy(raw)
    bad["shelves"][1]["type"] = "wardrobe"
    with pytest.raises(ValueError, match=r"shelves\[1\]\.type: unknown shelf type"):
        ds.market_from_json(bad)
    bad = copy.deepcopy(raw)
    bad["format"] = "something/0"
    with pytest.raises(ValueError, match="format"):
        ds.market_from_json(bad)


def test_refuses_absent_target(markets):
    with pytest.raises(ValueError, match="target: product 'caviar' is not in market 'A'"):
        markets[0].target_nodes("caviar")


def test_load_markets_from_file_and_folder(tmp_path, markets):
    (tmp_path / "one.json").write_text(json.dumps(markets[1].to_json()))
    (tmp_path / "set.json").write_text(json.dumps({"markets": [markets[0].to_json(), markets[2].to_json()]}))
    assert [m.name for m in ds.load_markets(tmp_path / "set.json")] == ["A", "C"]
    assert [m.name for m in ds.load_markets(tmp_path / "one.json")] == ["B"]
    folder = tmp_path / "folder"
    folder.mkdir()
    for m in markets[2:]:
        (folder / f"{m.name}.json").write_text(json.dumps(m.to_json()))
    assert [m.name for m in ds.load_markets(folder)] == ["C", "D"]
    with pytest.raises(ValueError, match=r"data: '.*missing.json': no such file"):
        ds.load_markets(tmp_path / "missing.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match=r"data: '.*broken.json': not valid JSON"):
        ds.load_markets(tmp_path / "broken.json")
    with pytest.raises(ValueError, match=r"data: '.*folder': is a folder"):
        ds.load_market(folder)


def test_plot_market(tmp_path, markets):
    from spatialzoo.figures import save

    axes = ds.plot_markets(markets[:2])
    assert len(axes) == 2 and all(ax.get_title() == f"market {m.name}" for ax, m in zip(axes, markets))
    path = save(axes, tmp_path / "m.png")
    assert path.stat().st_size > 10_000
