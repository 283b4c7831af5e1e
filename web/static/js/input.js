// The participant's controls: keyboard (arrows and WASD), or a gamepad / steering wheel through
// the Gamepad API, as {steer in [-1, 1] (+ = left), throttle in [0, 1], brake in [0, 1]}.
// Keyboard steering ramps towards full lock (like a driving game) so that a tap is a small
// correction; pedals are on/off. A gamepad's axes map through a calibration kept in
// localStorage: the stick or wheel (axis 0 unless calibrated) steers, triggers or pedals drive.
(function () {
  "use strict";
  const STEER_RATE = 2.5;     // keyboard: full lock in 0.4 s
  const CENTER_RATE = 4.0;    // keyboard: back to centre in 0.25 s
  const DEAD = 0.06;          // gamepad dead zone
  const keys = new Set();
  const LEFT = ["ArrowLeft", "KeyA"], RIGHT = ["ArrowRight", "KeyD"];
  const UP = ["ArrowUp", "KeyW"], DOWN = ["ArrowDown", "KeyS"];
  const ALL = new Set([...LEFT, ...RIGHT, ...UP, ...DOWN]);
  let steer = 0, last = performance.now(), lastKeyAt = 0;
  let calib = JSON.parse(localStorage.getItem("psn-calibration") || "null");
  let calibrating = null;

  addEventListener("keydown", (e) => {
    if (!ALL.has(e.code)) return;
    if (e.target && /^(INPUT|TEXTAREA|SELECT)$/.test(e.target.tagName)) return;
    keys.add(e.code); lastKeyAt = performance.now(); e.preventDefault();
  });
  addEventListener("keyup", (e) => { keys.delete(e.code); });
  addEventListener("blur", () => keys.clear());

  const any = (codes) => codes.some((c) => keys.has(c));

  function pad() {
    const pads = navigator.getGamepads ? navigator.getGamepads() : [];
    for (const p of pads) if (p && p.connected) return p;
    return null;
  }

  function axisValue(p, spec) {  // spec: {axis, min, max} -> 0..1 or -1..1
    const v = p.axes[spec.axis];
    if (v === undefined) return 0;
    const t = (v - spec.min) / ((spec.max - spec.min) || 1);
    return Math.min(Math.max(t, 0), 1);
  }

  function fromPad(p) {
    if (calib) {
      const s = axisValue(p, calib.steer) * 2 - 1;  // min = full left
      return { steer: Math.abs(s) < DEAD ? 0 : -s,  // axis minimum = full left = steer +1
               throttle: calib.throttle ? axisValue(p, calib.throttle) : 0,
               brake: calib.brake ? axisValue(p, calib.brake) : 0 };
    }
    const x = p.axes[0] || 0;
    const rt = p.buttons[7] ? p.buttons[7].value : 0, lt = p.buttons[6] ? p.buttons[6].value : 0;
    return { steer: Math.abs(x) < DEAD ? 0 : -x, throttle: rt, brake: lt };
  }

  function read() {
    const now = performance.now(), dt = Math.min((now - last) / 1000, 0.1);
    last = now;
    const p = pad();
    if (calibrating && p) {
      p.axes.forEach((v, i) => {
        const r = calibrating[i] || (calibrating[i] = { min: v, max: v, rest: v });
        r.min = Math.min(r.min, v); r.max = Math.max(r.max, v);
      });
    }
    const usePad = p && (performance.now() - lastKeyAt > 1000);
    if (usePad) {
      const c = fromPad(p);
      return { steer: clamp(c.steer, -1, 1), throttle: clamp(c.throttle, 0, 1),
               brake: clamp(c.brake, 0, 1), device: calib ? "wheel / gamepad (calibrated)"
                 : "gamepad: " + p.id.slice(0, 40) };
    }
    const target = (any(LEFT) ? 1 : 0) - (any(RIGHT) ? 1 : 0);
    if (target !== 0) steer += Math.sign(target - steer) * Math.min(STEER_RATE * dt, Math.abs(target - steer));
    else steer -= Math.sign(steer) * Math.min(CENTER_RATE * dt, Math.abs(steer));
    return { steer, throttle: any(UP) ? 1 : 0, brake: any(DOWN) ? 1 : 0, device: "keyboard" };
  }

  function clamp(v, lo, hi) { return Math.min(Math.max(Number.isFinite(v) ? v : 0, lo), hi); }

  function startCalibration() { calibrating = {}; }
  function finishCalibration() {
    if (!calibrating) return null;
    // the axis with the widest sweep steers; axes that rest at one end are pedals
    const ranges = Object.entries(calibrating).map(([i, r]) => ({ axis: +i, ...r,
      span: r.max - r.min }));
    ranges.sort((a, b) => b.span - a.span);
    const moved = ranges.filter((r) => r.span > 0.5);
    if (!moved.length) { calibrating = null; return null; }
    const steerAxis = moved.find((r) => Math.abs(r.rest - (r.min + r.max) / 2) < 0.3 * r.span)
      || moved[0];
    const pedals = moved.filter((r) => r !== steerAxis);
    const pedal = (r) => r && { axis: r.axis, min: r.rest, max: r.rest > (r.min + r.max) / 2 ? r.min : r.max };
    calib = { steer: { axis: steerAxis.axis, min: steerAxis.min, max: steerAxis.max },
              throttle: pedal(pedals[0]), brake: pedal(pedals[1]) };
    localStorage.setItem("psn-calibration", JSON.stringify(calib));
    calibrating = null;
    return calib;
  }
  function rawAxes() { const p = pad(); return p ? p.axes.map((v) => v.toFixed(2)) : []; }

  window.PsnInput = { read, startCalibration, finishCalibration, rawAxes,
                      hasPad: () => !!pad(), resetCalibration: () => {
                        calib = null; localStorage.removeItem("psn-calibration"); } };
})();
