"""The script injected into each tab: driving keys and the gamepad, sent in-band to viser.

viser 1.1.1 has no key-up events and its camera moves with WASD and the arrow keys, so the
page needs its own listeners. They sit on `window` in the capture phase, which runs before
viser's document listeners: `stopImmediatePropagation` keeps the camera still and
`preventDefault` keeps Space and the arrows from scrolling or pressing a focused button.
Text fields are left alone, so a driver name can still contain a "w"; anything else that has
the focus (a checkbox, a button, a dropdown whose list is closed) does not stop the keys from
driving, and Escape in a text field hands the keys back to the car.

The state travels as the value of a hidden per-client text input, through viser's own
websocket (`window.__viserMutable.sendMessage`, a private hook: viser is pinned exactly and a
browser test runs over this path). A heartbeat repeats it so the server can tell silence
from "nothing changed"; it runs on setInterval, so it does not wait for the 3D view to render
(an animation frame that finds it overdue sends it too, for when frames starve the timer), and
every change of the keys (or of the focus) is sent at once.
Each message also says whether the page has the focus and whether a text field holds it, so
the HUD can say why keys do not reach the car. When viser's socket is closed a banner in the
page says so (the server cannot tell this tab anything then). Re-injection after a reconnect
reuses the listeners of the first run.
"""

from __future__ import annotations

import json

from ndst_app.app.input import DRIVE_CODES

_TEMPLATE = r"""
(function () {
  const cfg = __CONFIG__;
  const st = window.__ndstInput || (window.__ndstInput = {
    keys: new Set(), seq: 0, evSeq: 0, evMs: 0, timer: null, installed: false, sent: 0,
    lastSent: 0, frameHook: false,
  });
  st.uuid = cfg.uuid;
  const DRIVE = new Set(cfg.codes);
  // Fields that take typed text keep their keys; a focused checkbox or button does not.
  const TEXT_TYPES = new Set(["text", "number", "search", "email", "password", "url", "tel"]);
  function isForm(t) {
    if (!t || !t.tagName) return false;
    const n = t.tagName;
    if (n === "INPUT") {
      // A dropdown (viser's are searchable comboboxes) takes typed text only while its list
      // is open: once an option is picked, it keeps the focus but the keys drive again.
      if (t.getAttribute("aria-haspopup") === "listbox" || t.getAttribute("role") === "combobox") {
        return t.getAttribute("aria-expanded") === "true";
      }
      return TEXT_TYPES.has((t.type || "text").toLowerCase()) && !t.readOnly && !t.disabled;
    }
    return n === "TEXTAREA" || t.isContentEditable;
  }
  function lostBanner(show) {
    let el = document.getElementById("ndst-connection-lost");
    if (!show) { if (el) el.remove(); return; }
    if (el) return;
    el = document.createElement("div");
    el.id = "ndst-connection-lost";
    el.setAttribute("data-testid", "connection-lost");
    el.style.cssText = "position:fixed;top:8px;left:50%;transform:translateX(-50%);" +
      "z-index:100000;background:#e03131;color:#fff;font:600 14px sans-serif;" +
      "padding:6px 12px;border-radius:6px;pointer-events:none";
    el.textContent = "Connection to the app lost: keys cannot reach the car (it brakes). " +
      "Reload the page once the app runs again.";
    document.body.appendChild(el);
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
    // viser swaps in a stub that only logs while its socket is closed.
    lostBanner(String(m.sendMessage).indexOf("not connected") >= 0);
    st.seq += 1;
    st.sent += 1;
    st.lastSent = performance.now();
    const msg = {seq: st.seq, keys: Array.from(st.keys), gp: pad(), hidden: document.hidden,
                 ev_seq: st.evSeq, ev_ms: st.evMs, ms: Date.now(),
                 typing: isForm(document.activeElement), focus: document.hasFocus()};
    m.sendMessage({type: "GuiUpdateMessage", uuid: st.uuid,
                   updates: {value: JSON.stringify(msg)}});
  };
  if (!st.installed) {
    st.installed = true;
    const onKey = (down) => (e) => {
      if (down && e.code === "Escape" && isForm(e.target)) {
        e.target.blur();  // out of the text field: the keys drive again
        return;
      }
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
    // Focus moving into or out of a text field changes where the keys go: tell the HUD now.
    document.addEventListener("focusin", (e) => {
      // A key released inside a text field never reaches us: release them all now.
      if (isForm(e.target)) st.keys.clear();
      st.send();
    });
    document.addEventListener("focusout", () => setTimeout(() => st.send(), 0));
    window.addEventListener("focus", () => st.send());
  }
  if (st.timer) clearInterval(st.timer);
  st.timer = setInterval(() => st.send(), cfg.heartbeat_ms);
  if (!st.frameHook) {
    // A second path, not the clock: while every frame of a software-rendered 3D view takes
    // most of a second, Chromium runs the frames and starves the timer (1.4 s between
    // heartbeats at 1920x1080 on a loaded 2-core machine). A frame that finds the heartbeat
    // overdue sends it, so the gaps stay one frame long.
    st.frameHook = true;
    const onFrame = () => {
      if (performance.now() - st.lastSent > cfg.heartbeat_ms) st.send();
      requestAnimationFrame(onFrame);
    };
    requestAnimationFrame(onFrame);
  }
  st.send();
})();
"""


def input_script(uuid: str, heartbeat_ms: int) -> str:
    """The script for one client, sending to the hidden text input `uuid`."""
    cfg = {"uuid": uuid, "heartbeat_ms": int(heartbeat_ms), "codes": sorted(DRIVE_CODES)}
    return _TEMPLATE.replace("__CONFIG__", json.dumps(cfg))
