"""The code-made part shapes: closed-form diameters and sizes, units, symmetries, colours, a loadable BOP folder."""

import numpy as np
import pytest

from partpose.data.catalog import Catalog, check_units
from partpose.geometry.pose import Pose
from partpose.synth import shapes


@pytest.fixture(scope="module")
def catalog(tmp_path_factory):
    return Catalog.from_dir(shapes.write_models(tmp_path_factory.mktemp("shapes") / "models"))


def test_each_shape_loads_with_closed_form_diameter_in_mm(catalog):
    assert catalog.obj_ids == [101, 102, 103, 104]
    # (100^2 + 40^2 + 50^2)^0.5; (47^2 + 220^2)^0.5; (44^2 + 18^2)^0.5; (90^2 + 60^2 + 40^2)^0.5
    expected = {101: 118.7434, 102: 224.9644, 103: 47.5395, 104: 115.3256}
    for oid, d in expected.items():
        assert shapes.CLOSED_FORM_DIAMETER_MM[oid] == pytest.approx(d, abs=1e-3)
        m = catalog[oid]
        assert m.diameter == pytest.approx(d, abs=1e-3)  # from the PLY (mm, no scaling)
        assert catalog.info(oid)["diameter"] == pytest.approx(d, abs=1e-3)  # models_info.json
        check_units(m.diameter, "mm")  # plausible in mm ...
        with pytest.raises(Exception, match="implausibly small"):
            check_units(m.diameter / 1000.0, "mm")  # ... and the same part in metres is flagged
        lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
        np.testing.assert_allclose(lo + hi, 0.0, atol=1e-4)  # centred on the bounding box


def test_sizes_thin_tall_small(catalog):
    s = {o: sorted(catalog.info(o)[f"size_{a}"] for a in "xyz") for o in catalog.obj_ids}
    assert s[101] == pytest.approx([40.0, 50.0, 100.0])  # bracket: outer box; its plate is 12 mm thick
    assert shapes.BracketSize().thickness_mm == 12.0
    assert s[102][2] == pytest.approx(220.0)  # tall bottle
    assert s[103][2] == pytest.approx(44.0)  # small nut: 44 mm across corners
    assert catalog[101].faces.shape == (20, 3)


def test_closed_watertight_outward(catalog):
    import trimesh

    vol = {101: 100 * 40 * 12 + 12 * 40 * 38, 103: (1.5 * np.sqrt(3) * 22**2 - np.pi * 100) * 18}
    for oid in (101, 103):
        m = catalog[oid]
        t = trimesh.Trimesh(m.vertices, m.faces, process=False)
        assert t.is_watertight and t.is_winding_consistent
        assert t.volume == pytest.approx(vol[oid], rel=0.01)  # positive: outward faces (hole polygon: 1 %)
    for oid in (102, 104):  # a bump / boss with the face inside the body left out: not closed, still outward
        t = trimesh.Trimesh(catalog[oid].vertices, catalog[oid].faces, process=False)
        assert t.is_winding_consistent and t.volume > 0


def test_symmetries_and_colours(catalog):
    nut = catalog[103]
    assert nut.symmetric and len(nut.symmetries) == 12  # the hexagonal prism's rotations (identity included)
    pts = nut.vertices.astype(np.float64)
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    for S in nut.symmetries:
        assert tree.query(S.apply(pts))[0].max() < 1e-4  # each maps the mesh onto itself
    for oid in (101, 102, 104):
        assert not catalog[oid].symmetric
    plain = shapes.bottle(size=shapes.BottleSize(bump_depth_mm=0.0))
    assert plain.symmetric and plain.info["symmetries_continuous"][0]["axis"] == [0, 0, 1]
    # the bump makes the bottle near-symmetric only: a 180-degree turn about its axis moves the bump
    b = catalog[102].vertices.astype(np.float64)
    turned = Pose(np.diag([-1.0, -1.0, 1.0]), np.zeros(3)).apply(b)
    assert cKDTree(b).query(turned)[0].max() > 50.0
    assert catalog[104].colors is None  # the colourless mesh
    assert catalog[101].colors is not None and catalog[102].colors is not None


def test_mixed_folder_links_other_models(tmp_path):
    src = tmp_path / "a"
    shapes.write_models(src, [shapes.hex_nut(7)])
    out = shapes.write_models(tmp_path / "b", [shapes.bracket()], link_from=src)
    cat = Catalog.from_dir(out)
    assert cat.obj_ids == [7, 101]
    assert cat[7].symmetric and cat[7].diameter == pytest.approx(47.5395, abs=1e-3)
    with pytest.raises(ValueError):
        shapes.write_models(tmp_path / "c", [shapes.hex_nut(7)], link_from=src)


def test_extra_shapes_grow_the_catalog_to_16(tmp_path):
    extra = {o: f() for o, f in shapes.EXTRA_SHAPES.items()}
    assert sorted(extra) == [105, 106, 107, 108] and all(m.obj_id == o for o, m in extra.items())
    assert extra[105].info["symmetries_continuous"][0]["axis"] == [0, 0, 1]  # the bottle without its bump
    assert extra[107].symmetric and extra[107].diameter == pytest.approx(np.hypot(30.0, 12.0), abs=1e-3)
    assert extra[106].diameter == pytest.approx(np.sqrt(150**2 + 30**2 + 35**2), abs=1e-3)
