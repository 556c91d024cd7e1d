"""The app accepts only what its widgets can send (issue 17, item 9): a number held to its
widget's range, a choice to the widget's options, at one point (app/gui_values.py)."""

from __future__ import annotations

import math

import pytest

from ndst_app.app.gui_values import UNBOUNDED, GuiValues, checked


class Widget:
    """A viser handle as gui_values sees it: a value and the server's own min/max/options."""

    def __init__(self, value, options=None, min=None, max=None) -> None:  # noqa: A002
        self.value = value
        self.set_to: list = []
        if options is not None:
            self.options = tuple(options)
        self.min, self.max = min, max

    def __setattr__(self, name, value):
        if name == "value" and "set_to" in self.__dict__:
            self.set_to.append(value)
        super().__setattr__(name, value)


def slider() -> Widget:
    return Widget(20.0, min=0.0, max=40.0)


@pytest.mark.parametrize(
    ("sent", "held"),
    [(float("nan"), None), (1e308, 40.0), (-50.0, 0.0), (float("inf"), 40.0), (12.5, 12.5)]
    + [(10**400, 40.0), (-(10**400), 0.0), (True, None), ("20", None)],
    ids=["nan", "1e308", "-50", "inf", "12.5", "10^400", "-10^400", "bool", "str"],
)
def test_a_slider_value_is_clamped_into_the_widgets_range(sent, held):
    assert checked(slider(), sent) == held


def test_a_choice_must_be_one_of_the_widgets_options():
    track = Widget("circuit-test", options=("circuit-test", "ndst-train"))
    assert checked(track, "ndst-train") == "ndst-train"
    for hostile in ("/etc/passwd", "../assets/tracks/x.json", "", 5, None):
        assert checked(track, hostile) is None


def test_checkboxes_texts_and_unbounded_numbers():
    assert checked(Widget(True), False) is False and checked(Widget(True), 1) is None
    assert checked(Widget("alice"), "bob") == "bob"
    assert checked(Widget("alice"), "x" * 10_000) is None
    seed = Widget(0, min=0)
    assert checked(seed, 10**30) == int(UNBOUNDED) and checked(seed, -3) == 0
    assert checked(seed, 2.6) == 3 and isinstance(checked(seed, 2.6), int)
    assert checked(seed, 10**30, high=2**31 - 1) == 2**31 - 1


def test_accept_puts_a_value_back_or_clamps_it():
    values = GuiValues()
    speed, track = slider(), Widget("a", options=("a", "b"))
    values.register_all([speed, track])
    speed.value = float("nan")
    assert values.accept(speed) is False and speed.value == 20.0
    speed.value = 1e308
    assert values.accept(speed) is True and speed.value == 40.0
    speed.value = 30.0
    assert values.accept(speed) is True and speed.value == 30.0
    speed.value = float("nan")
    assert values.accept(speed) is False and speed.value == 30.0  # the last accepted one
    track.value = "/etc/passwd"
    assert values.accept(track) is False and track.value == "a"


def test_accept_all_holds_every_widget_an_action_reads():
    values = GuiValues()
    speed, epochs = slider(), Widget(10, min=1, max=200)
    values.register_all([speed, epochs])
    speed.value, epochs.value = -50.0, 10**12
    values.accept_all()
    assert speed.value == 0.0 and epochs.value == 200
    assert all(math.isfinite(w.value) for w in (speed, epochs))


def test_a_restored_choice_the_server_no_longer_offers_falls_back_to_the_first():
    values = GuiValues()
    model = Widget("personal:a/1", options=("personal:a/1",))
    values.register(model)
    model.options = ("baseline", "personal:a/2")  # set_choices without a callback
    model.value = "/etc/passwd"
    assert values.accept(model) is False and model.value == "baseline"


def test_an_unregistered_widget_is_left_alone():
    w = slider()
    w.value = float("nan")
    assert GuiValues().accept(w) is True and math.isnan(w.value) and len(w.set_to) == 1


@pytest.mark.slow  # a viser server and the app's loop
def test_the_app_ignores_a_hostile_set_speed_and_track(tmp_path):
    from ndst_app.app.server import App
    from ndst_app.app.settings import AppConfig

    cfg = AppConfig(
        sessions_dir=tmp_path / "s",
        models_dir=tmp_path / "m",
        port=0,
        open_browser=False,
        warm_up_models=False,
    )
    app = App(cfg)
    try:
        app.hub.set_controller(7)
        h = app.panels.h
        track_before = app.loop.track.name

        def client_sets(handle, value) -> None:
            # What viser does with a GuiUpdateMessage: the value as sent, then the callbacks.
            from viser import GuiEvent

            handle._impl.value = value
            for cb in list(handle._impl.update_cb):
                cb(GuiEvent(client=None, client_id=7, target=handle))
            for _ in range(3):
                app.loop.tick()

        for hostile in (float("nan"), 1e308, -50.0):
            client_sets(h.set_speed, hostile)
            assert math.isfinite(app.loop.target.speed_mps)
            assert 0.0 <= app.loop.target.speed_mps <= 40.0
            assert 0.0 <= h.set_speed.value <= 40.0
        client_sets(h.track, "/etc/passwd")
        assert h.track.value == track_before and app.loop.track.name == track_before
    finally:
        app.loop.shutdown()
        app.server.stop()
