"""Panels read no file in draw() (addon/ui/panels.py). The bpy module has no window, so Blender's
own panel drawing cannot run here: the panels' ``draw`` functions are called with a recording
stand-in for ``UILayout`` (the same calls, their text kept), while every way to a mesh file is
made to fail: ``read_mesh`` (all reading goes through it, cached or not), the series range, and
``open`` on the data files. What a panel shows about a file comes from the render state's cache;
when it is missing, drawing schedules the read on a timer (run here by hand, as Blender's event
loop would), and a failed read is cached too."""
import builtins
import types

import bpy
import pytest

from conftest import box_tets, save_tets


class Layout:
    """Records what a panel draws: every call, with the labels' text."""

    def __init__(self, log):
        self.log = log

    def __getattr__(self, name):
        def call(*args, **kw):
            self.log.append((name, kw.get("text", args[0] if name == "label" and args else None),
                             args[1] if name == "prop" and len(args) > 1 else None))
            return Layout(self.log) if name in ("column", "row", "box", "split") else types.SimpleNamespace()
        return call

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)


def _count_reads(monkeypatch) -> list:
    """The mesh reads from now on (each call's path), reading as before."""
    from pbvr.addon.core import mesh as mesh_mod

    real = mesh_mod.read_mesh
    reads = []

    def counting(*a, **kw):
        reads.append(a[:1])
        return real(*a, **kw)

    monkeypatch.setattr(mesh_mod, "read_mesh", counting)
    return reads


def _draw_everything(obj, scene):
    from pbvr.addon.ui import panels

    log = []
    ctx = types.SimpleNamespace(object=obj, active_object=obj, scene=scene, engine="PBVR")
    for cls in (panels.PBVR_PT_render, panels.PBVR_PT_volume, panels.PBVR_PT_sidebar):
        cls.draw(types.SimpleNamespace(layout=Layout(log)), ctx)
    return log


def _labels(log):
    return [text for name, text, _ in log if name == "label" and text]


@pytest.fixture
def no_reads(monkeypatch, tmp_path):
    """Any read of a mesh file fails the test; returns the list of attempted reads."""
    from pbvr.addon.core import mesh as mesh_mod
    from pbvr.addon.core import series

    tried = []

    def refuse(name):
        def fn(*a, **kw):
            tried.append((name, a[:1]))
            raise AssertionError(f"{name} called while drawing")
        return fn

    real_open = builtins.open

    def guarded_open(file, *a, **kw):
        if str(file).startswith(str(tmp_path)):
            tried.append(("open", file))
        return real_open(file, *a, **kw)

    def install():
        monkeypatch.setattr(mesh_mod, "read_mesh", refuse("read_mesh"))
        monkeypatch.setattr(series, "series_range", refuse("series_range"))
        monkeypatch.setattr(series, "step_count", refuse("step_count"))
        monkeypatch.setattr(builtins, "open", guarded_open)
        return tried

    return install


def _series(tmp_path):
    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3))
    for k in range(3):
        save_tets(tmp_path / f"ser_{k}.vtu", pts, tets, point_data={"s": (k + 1) * pts[:, 0]})
    return str(tmp_path / "ser_#.vtu")


def test_draw_reads_no_file_and_shows_the_cached_series(scene, tmp_path, no_reads):
    from pbvr.addon import api
    from pbvr.addon.ui import panels

    obj = api.import_volume(_series(tmp_path), field="s")  # the import fills the panel's cache
    api.STATE.file_infos.clear()  # as after reopening a .blend: nothing known about the file yet
    panels._PENDING.clear()
    tried = no_reads()
    log = _draw_everything(obj, scene)
    assert tried == []
    assert "Reading the mesh file..." in _labels(log)
    fn = panels._PENDING[obj.name]  # the read is scheduled once, not done in draw()
    assert bpy.app.timers.is_registered(fn)
    _draw_everything(obj, scene)
    assert panels._PENDING[obj.name] is fn and tried == []
    bpy.app.timers.unregister(fn)


def test_the_timer_reads_once_and_draw_shows_it(scene, tmp_path, monkeypatch):
    from pbvr.addon import api
    from pbvr.addon.ui import panels
    from pbvr.addon.scene import volumes

    obj = api.import_volume(_series(tmp_path), field="s")
    api.STATE.file_infos.clear()
    panels._PENDING.clear()
    reads = _count_reads(monkeypatch)
    log = _draw_everything(obj, scene)
    assert reads == [] and "Reading the mesh file..." in _labels(log)
    fn = panels._PENDING[obj.name]
    bpy.app.timers.unregister(fn)
    fn()  # what Blender's event loop does after the redraw
    assert len(reads) == 1 and obj.name not in panels._PENDING
    for _ in range(3):
        log = _draw_everything(obj, scene)
    assert len(reads) == 1  # drawn from the cache
    assert "Time series: 3 steps" in _labels(log)
    assert ("prop", None, "time_mapping") in log
    assert "s" in volumes.file_info(obj.pbvr_volume).fields  # what the field search offers


def test_a_broken_file_is_read_once_and_its_error_shown(scene, tmp_path, monkeypatch):
    from pbvr.addon import api
    from pbvr.addon.ui import panels

    pts, tets = box_tets((-1, -1, -1), (1, 1, 1), n=(3, 3, 3))
    obj = api.import_volume(save_tets(tmp_path / "v.vtu", pts, tets, point_data={"s": pts[:, 0]}), field="s")
    bad = tmp_path / "bad.vtu"
    bad.write_text("<VTKFile> not a mesh")
    obj.pbvr_volume.filepath = str(bad)
    panels._PENDING.clear()
    reads = _count_reads(monkeypatch)
    _draw_everything(obj, scene)
    fn = panels._PENDING[obj.name]
    bpy.app.timers.unregister(fn)
    fn()
    assert len(reads) == 1
    for _ in range(3):
        log = _draw_everything(obj, scene)
    assert len(reads) == 1 and not panels._PENDING  # the failure is cached: no new read scheduled
    errors = [t for n, t, _ in log if n == "label" and t and t not in ("Reading the mesh file...",)
              and "bad.vtu" in t]
    assert errors, _labels(log)
    assert not any(t.startswith("Time series") for t in _labels(log))
    # the field search (a popup, not draw) answers from the same cache: no read either
    from pbvr.addon.ui import properties

    assert properties._field_search(obj.pbvr_volume, None, "") == [] and len(reads) == 1


def test_render_settings_are_split_into_closed_sub_panels_each_row_once(scene):
    """Render Properties > PBVR: the basics in the panel, Sampling, Performance, Colour Legend,
    Farm and Debug as closed sub-panels; every setting of the table drawn exactly once (a header
    checkbox or a row), in Blender's idiom (lengths in scene units, fractions as factors)."""
    import bpy

    from conftest import RecordingLayout
    from pbvr.addon.core import settings
    from pbvr.addon.ui import panels

    ctx = types.SimpleNamespace(scene=scene, engine="PBVR")
    drawn = {}
    calls = []
    panels.PBVR_PT_render.draw(types.SimpleNamespace(layout=RecordingLayout(calls)), ctx)
    drawn["basics"] = [c[1][1] for c in calls if c[0] == "prop"]
    scene.pbvr.sampling = "STRATIFIED"  # strata shows only then
    for cls in panels.SETTINGS_SUBPANELS:
        assert cls.bl_parent_id == "PBVR_PT_render" and "DEFAULT_CLOSED" in cls.bl_options
        calls = []
        holder = types.SimpleNamespace(layout=RecordingLayout(calls), group=cls.group)
        cls.draw_header(holder, ctx)
        cls.draw(holder, ctx)
        drawn[cls.group] = [c[1][1] for c in calls if c[0] == "prop"]
    assert [label for _, label in settings.GROUPS[1:]] == [c.bl_label for c in panels.SETTINGS_SUBPANELS] == \
        ["Sampling", "Performance", "Colour Legend", "Farm", "Debug"]
    flat = [n for names in drawn.values() for n in names]
    assert sorted(flat) == sorted(s.name for s in settings.RENDER)  # each once
    assert {"repetition_level", "subpixel_level", "target_error", "denoise"} <= set(drawn["basics"])
    assert {"first_repetition"} == set(drawn["farm"]) and {"optical_depth_cut"} == set(drawn["debug"])
    assert drawn["legend"][0] == "legend"  # the header's checkbox
    rna = bpy.types.Scene.bl_rna.properties["pbvr"].fixed_type.properties
    assert rna["particle_radius"].subtype == "DISTANCE" and rna["particle_radius"].unit == "LENGTH"
    assert rna["legend_size"].subtype == "FACTOR"
    vol = bpy.types.Object.bl_rna.properties["pbvr_volume"].fixed_type.properties
    assert vol["unit_length"].unit == "LENGTH"
    point = vol["opacity_points"].fixed_type.properties
    assert point["alpha"].subtype == "FACTOR" and point["position"].subtype == "FACTOR"


def test_clip_objects_are_a_list_with_add_and_remove(scene, tmp_path):
    import bpy

    from conftest import RecordingLayout
    from pbvr.addon.ui import panels

    assert bpy.ops.pbvr.clip_add(kind="PLANE") == {"FINISHED"}
    assert bpy.ops.pbvr.clip_add(kind="BOX") == {"FINISHED"}
    s = scene.pbvr
    assert len(s.clip_objects) == 2 and s.clip_objects_index == 1  # the new entry is the active one
    calls = []
    panels.PBVR_PT_clipping.draw(types.SimpleNamespace(layout=RecordingLayout(calls)),
                                 types.SimpleNamespace(scene=scene))
    lists = [c for c in calls if c[0] == "template_list"]
    assert len(lists) == 1 and lists[0][1][0] == "PBVR_UL_clip_objects" and lists[0][1][3:] == ("clip_objects", s,
                                                                                               "clip_objects_index")
    item_calls = []
    panels.PBVR_UL_clip_objects.draw_item(None, bpy.context, RecordingLayout(item_calls), s, s.clip_objects[0], 0,
                                          s, "clip_objects_index", 0)
    assert [c[1][1] for c in item_calls if c[0] == "prop"] == ["enabled", "object", "kind"]
    assert bpy.ops.pbvr.clip_remove(index=1) == {"FINISHED"}
    assert len(s.clip_objects) == 1 and s.clip_objects_index == 0
