"""The script injected into each tab: driving keys and the gamepad, sent in-band to viser.

viser 1.1.1 has no key-up events and its camera moves with WASD and the arrow keys, so the
page needs its own listeners. They sit on `window` in the capture phase, which runs before
viser's document listeners: `stopImmediatePropagation` keeps the camera still and
`preventDefault` keeps Space and the arrows from scrolling or pressing a focused button.
Text fields are left alone, so a driver name can still contain a "w" (a focused checkbox or
button is not a text field: after a click, the keys drive again).

The state travels as the value of a hidden per-client text input, through viser's own
websocket (`window.__viserMutable.sendMessage`, a private hook: viser is pinned exactly and a
browser test runs over this path). A heartbeat repeats it so the server can tell silence
from "nothing changed". Re-injection after a reconnect reuses the listeners of the first run.
"""

from __future__ import annotations

import json

from ndst_app.app.input import DRIVE_CODES

_TEMPLATE = r"""
(function () {
  const cfg = __CONFIG__;
  const st = window.__ndstInput || (window.__ndstInput = {
    keys: new Set(), seq: 0, evSeq: 0, evMs: 0, timer: null, installed: false, sent: 0,
  });
  st.uuid = cfg.uuid;
  const DRIVE = new Set(cfg.codes);
  // Fields that take typed text keep their keys; a focused checkbox or button does not.
  const TEXT_TYPES = new Set(["text", "number", "search", "email", "password", "url", "tel"]);
  function isForm(t) {
    if (!t || !t.tagName) return false;
    const n = t.tagName;
    if (n === "INPUT") return TEXT_TYPES.has((t.type || "text").toLowerCase());
    return n === "TEXTAREA" || n === "SELECT" || t.isContentEditable;
  }
  function pad() {
    const pads = navigator.getGamepads ? navigator.getGamepads() : [];
    for (const g of pads) {
      if (g && g.connected) {
        const b = g.buttons;
        return [g.axes.length ? g.axes[0] : 0, b.length > 7 ? b[7].value : 0,
                b.length > 6 ? b[6].value : 0];
      }
    }
    return null;
  }
  st.send = function () {
    const m = window.__viserMutable;
    if (!m || !m.sendMessage) return;
    st.seq += 1;
    st.sent += 1;
    const msg = {seq: st.seq, keys: Array.from(st.keys), gp: pad(), hidden: document.hidden,
                 ev_seq: st.evSeq, ev_ms: st.evMs, ms: Date.now()};
    m.sendMessage({type: "GuiUpdateMessage", uuid: st.uuid,
                   updates: {value: JSON.stringify(msg)}});
  };
  if (!st.installed) {
    st.installed = true;
    const onKey = (down) => (e) => {
      if (!DRIVE.has(e.code) || isForm(e.target)) return;
      e.preventDefault();
      e.stopImmediatePropagation();
      if (down) {
        if (st.keys.has(e.code)) return;  // auto-repeat
        st.keys.add(e.code);
      } else if (!st.keys.delete(e.code)) {
        return;
      }
      st.evSeq += 1;
      // When the key went down, not when a busy page got round to handling it.
      st.evMs = e.timeStamp > 0 ? performance.timeOrigin + e.timeStamp : Date.now();
      st.send();
    };
    window.addEventListener("keydown", onKey(true), true);
    window.addEventListener("keyup", onKey(false), true);
    // A blurred window swallows key-ups: release everything rather than drive on.
    window.addEventListener("blur", () => { st.keys.clear(); st.send(); });
    document.addEventListener("visibilitychange", () => {
      if (document.hidden) st.keys.clear();
      st.send();
    });
  }
  if (st.timer) clearInterval(st.timer);
  st.timer = setInterval(() => st.send(), cfg.heartbeat_ms);
  st.send();
})();
"""


def input_script(uuid: str, heartbeat_ms: int) -> str:
    """The script for one client, sending to the hidden text input `uuid`."""
    cfg = {"uuid": uuid, "heartbeat_ms": int(heartbeat_ms), "codes": sorted(DRIVE_CODES)}
    return _TEMPLATE.replace("__CONFIG__", json.dumps(cfg))
