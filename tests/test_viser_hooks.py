"""The start-up check of viser's version and of the private names the app's hooks use."""

from __future__ import annotations

import importlib.metadata
import re
import tomllib
from pathlib import Path

import pytest
import viser
from conftest import serve_argv

from ndst_app.app import viser_hooks
from ndst_app.app.viser_hooks import TESTED_VISER, ViserMismatch, check_viser_version

ROOT = Path(__file__).resolve().parents[1]
HINT = "install with `pip install -c constraints.txt -e .`"


def fake_viser_version(monkeypatch: pytest.MonkeyPatch, version: str) -> None:
    real = importlib.metadata.version
    monkeypatch.setattr(
        importlib.metadata, "version", lambda name: version if name == "viser" else real(name)
    )


def test_the_installed_viser_passes():
    assert viser_hooks.viser_problem() is None
    check_viser_version()


def test_the_tested_range_is_the_pin_in_pyproject():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (pin,) = [d for d in deps if re.match(r"viser\b", d)]
    m = re.fullmatch(r"viser==([\d.]+)", pin.replace(" ", ""))
    assert m is not None, f"{pin}: the check expects viser pinned to one release"
    assert (m[1], m[1]) == TESTED_VISER


@pytest.mark.parametrize("version", ["1.2.0", "1.1.0", "0.2.7", "2.0.0rc1"])
def test_an_untested_version_fails_with_one_clear_line(monkeypatch, version):
    fake_viser_version(monkeypatch, version)
    with pytest.raises(ViserMismatch) as err:
        check_viser_version()
    low, high = TESTED_VISER
    tested = low if low == high else f"{low}..{high}"
    assert str(err.value) == (
        f"viser {version} is installed; ndst-app's private hooks were written for {tested}: {HINT}"
    )


def test_a_build_of_the_tested_release_passes(monkeypatch):
    fake_viser_version(monkeypatch, TESTED_VISER[0] + ".post1")
    assert viser_hooks.viser_problem() is None


def test_a_missing_message_class_is_named(monkeypatch):
    monkeypatch.delattr(viser_hooks._messages, "RunJavascriptMessage")
    problem = viser_hooks.viser_problem()
    assert problem is not None and "\n" not in problem
    assert "lacks viser._messages.RunJavascriptMessage" in problem and HINT in problem


def test_a_client_without_its_websocket_attribute_is_named(monkeypatch):
    def init(self, *args, **kwargs):  # a viser whose client keeps its connection elsewhere
        self._connection = args

    monkeypatch.setattr(viser.ClientHandle, "__init__", init)
    problem = viser_hooks.viser_problem()
    assert problem is not None and "viser.ClientHandle._websock_connection" in problem


def test_a_release_without_the_private_module_is_named_not_an_import_error(monkeypatch):
    assert viser_hooks._private_module("_no_such_module") is None
    monkeypatch.setattr(viser_hooks, "_gui_handles", None)
    problem = viser_hooks.viser_problem()
    assert problem is not None and "viser._gui_handles._GuiHandle._impl" in problem
    assert "viser._gui_handles._GuiHandleState.uuid" in problem


def test_serve_stops_with_the_line_instead_of_a_traceback(monkeypatch, tmp_path, capsys):
    from ndst_app.cli import main

    fake_viser_version(monkeypatch, "9.0.0")
    code = main(serve_argv(tmp_path))
    err = capsys.readouterr().err
    assert code == 2
    assert err.splitlines() == [
        "ndst-app serve: error: viser 9.0.0 is installed; ndst-app's private hooks were "
        f"written for {TESTED_VISER[0]}: {HINT}"
    ]
    assert not (tmp_path / "sessions").exists()  # it stopped before starting anything
