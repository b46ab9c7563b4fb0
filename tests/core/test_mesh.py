import numpy as np
import pytest

from disco_core.errors import MeshError
from disco_core.geometry.mesh import check_mesh, load_mesh, make_mesh

TET_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def test_tetrahedron_areas_and_adjacency():
    m = make_mesh(TET_V, TET_F)
    assert m.edges.shape == (6, 2)
    assert np.isclose(m.face_areas.sum(), 1.5 + np.sqrt(3) / 2)
    assert np.isclose(m.vertex_areas.sum(), m.face_areas.sum())
    assert m.adjacency.nnz == 12
    assert np.allclose(m.adjacency[1, 2], np.sqrt(2))


@pytest.mark.parametrize("faces, msg", [
    (np.array([[0, 1, 1]]), "repeat a vertex"),
    (np.array([[0, 1, 9]]), "out of range"),
])
def test_bad_faces_rejected(faces, msg):
    with pytest.raises(MeshError, match=msg):
        check_mesh(TET_V, faces)


def test_degenerate_and_nonmanifold_rejected():
    v = np.vstack([TET_V, [[2, 0, 0]]])
    with pytest.raises(MeshError, match="zero-area"):
        check_mesh(v, np.array([[0, 1, 4], [0, 2, 3]]))
    v2 = np.vstack([TET_V, [[0, 0, -1]]])
    f2 = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])  # edge (0,1) shared by three faces
    with pytest.raises(MeshError, match="non-manifold"):
        check_mesh(v2, f2)
    with pytest.raises(MeshError, match="NaN"):
        check_mesh(np.where(TET_V == 1, np.nan, TET_V), TET_F)


def test_sliver_edges_are_floored():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1e-7, 0], [0.5, -1, 0]], float)
    m = make_mesh(v, np.array([[0, 1, 2], [0, 3, 1]]))
    assert np.all(np.isfinite(m.edge_lengths)) and m.edge_lengths.min() > 0


def test_load_converts_units_and_up(tmp_path):
    import trimesh

    p = tmp_path / "t.ply"
    trimesh.Trimesh(TET_V, TET_F, process=False).export(p)
    m = load_mesh(p, unit="cm", up="y")
    # y-up file: file (x, y, z) -> (x, -z, y), then cm -> mm
    assert np.allclose(m.vertices[2], [0, 0, 10])
    assert np.allclose(m.vertices[3], [0, -10, 0])
    with pytest.raises(MeshError, match="not found"):
        load_mesh(tmp_path / "missing.ply")


def test_research_meshes_load(shared_mesh_path):
    m = load_mesh(shared_mesh_path("horse_8k.ply"), unit="m")
    assert m.n_vertices == 8001 and m.components.max() == 0
    with pytest.raises(MeshError):
        load_mesh(shared_mesh_path("bun_zipper_res2.ply"), unit="m")
