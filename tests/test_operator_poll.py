"""Operators that need a volume say so in poll(): greyed out (with the reason as the tooltip) in an
empty scene, or, for those acting on the active volume, when the active object is not one; and
available once there is one."""
from __future__ import annotations

import pytest

ON_ACTIVE_VOLUME = ("boundary_surface", "isosurface", "streamlines", "hyperstreamlines", "tf_graph_create",
                    "histogram", "keyframe_opacity_curve", "load_preset", "save_preset", "opacity_point_add",
                    "opacity_point_remove")
ON_ANY_VOLUME = ("generate_particles", "setup_cycles", "export_exr")


def _polls(bpy):
    return {name: getattr(bpy.ops.pbvr, name).poll() for name in ON_ACTIVE_VOLUME + ON_ANY_VOLUME}


def test_volume_operators_poll_false_without_a_volume_and_true_with_one(scene, tmp_path):
    import bpy

    from conftest import box_tets, save_tets

    assert not any(_polls(bpy).values()), _polls(bpy)
    assert bpy.ops.pbvr.import_volume.poll()  # importing needs nothing
    pts, tets = box_tets((0, 0, 0), (1, 1, 1), n=(2, 2, 2))
    path = str(tmp_path / "box.vtu")
    save_tets(path, pts, tets, point_data={"s": pts[:, 0]})
    assert bpy.ops.pbvr.import_volume(filepath=path, field="s", standard_view=False) == {"FINISHED"}
    assert all(_polls(bpy).values()), _polls(bpy)
    # another object active: the operators on the active volume wait; those on the scene's do not
    bpy.ops.object.empty_add()
    polls = _polls(bpy)
    assert not any(polls[n] for n in ON_ACTIVE_VOLUME), polls
    assert all(polls[n] for n in ON_ANY_VOLUME), polls


@pytest.mark.parametrize("name", ["isosurface", "generate_particles"])
def test_a_refused_poll_is_an_error_that_says_what_is_missing(scene, name):
    import bpy

    with pytest.raises(RuntimeError, match="PBVR volume"):
        getattr(bpy.ops.pbvr, name)()
