"""One error base and one translation (issue 10 §4): every user error of the core derives from
PBVRError, and the operators, the render engine and the command line all word them through
core/errors.user_message (tests/test_bad_input.py checks the texts users see end to end)."""
from __future__ import annotations

import pytest

from pbvr.addon.core import errors


def test_every_core_error_is_a_pbvr_error():
    from pbvr.addon.cli import main as cli
    from pbvr.addon.core import camera, exr, fields, geometry, mesh, reference, sampling, streaming
    from pbvr.addon.core import transfer_function, vtk_read

    for cls in (mesh.MeshError, reference.ReferenceRenderError, vtk_read.ReadError, fields.FieldError,
                geometry.GeometryError, transfer_function.TransferFunctionError, camera.CameraError,
                sampling.ParticleBudgetError, streaming.StreamingUnsupported, exr.OutputError, cli.CLIError):
        assert issubclass(cls, errors.PBVRError), cls
        assert issubclass(cls, ValueError)  # as before: code catching ValueError still does
    assert issubclass(exr.OutputError, OSError)


def test_user_message():
    assert errors.user_message(errors.PBVRError("a.vtu: no such file\nmore")) == "a.vtu: no such file\nmore"
    assert errors.user_message(errors.PBVRError("one\ntwo"), first_line=True) == "one"
    assert errors.user_message(PermissionError(13, "Permission denied", "/x.exr")).endswith("'/x.exr'")
    assert errors.user_message(errors.PBVRError("")) == "PBVRError"
    for bug in (ValueError("plain"), KeyError("k"), ZeroDivisionError()):
        assert errors.user_message(bug) is None
    assert errors.internal_message(KeyError("k"), "the PBVR render") == "internal error in the PBVR render: KeyError: 'k'"


def test_about_names_the_subject():
    from pbvr.addon.core.mesh import MeshError

    with pytest.raises(errors.PBVRError, match=r"^Volume: field 's' \.\.\.$"):
        with errors.about("Volume"):
            raise MeshError("field 's' ...")
    with pytest.raises(KeyError):  # a bug is not reworded
        with errors.about("Volume"):
            raise KeyError("k")


def test_operator_reports_user_errors_and_names_bugs(blender):
    from pbvr.operators.common import reports_errors

    class Op:
        bl_label = "Test"

        def __init__(self):
            self.reports = []

        def report(self, kind, msg):
            self.reports.append((kind, msg))

    def failing(exc):
        @reports_errors
        def execute(self, context):
            raise exc
        return execute

    op = Op()
    assert failing(errors.PBVRError("bad field"))(op, None) == {"CANCELLED"}
    assert failing(ValueError("oops"))(op, None) == {"CANCELLED"}
    assert op.reports == [({"ERROR"}, "bad field"), ({"ERROR"}, "internal error in PBVR (Test): ValueError: oops")]
