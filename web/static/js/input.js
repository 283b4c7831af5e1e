// The participant's controls, read on the page and handed to the control worker: keyboard
// (arrows and WASD) as key states, a gamepad or steering wheel (Gamepad API) as values mapped
// through a calibration kept in localStorage. The worker (control-worker.js) shapes and sends.
(function () {
  "use strict";
  const DEAD = 0.06;  // gamepad dead zone
  const LEFT = ["ArrowLeft", "KeyA"], RIGHT = ["ArrowRight", "KeyD"];
  const UP = ["ArrowUp", "KeyW"], DOWN = ["ArrowDown", "KeyS"];
  const ALL = new Set([...LEFT, ...RIGHT, ...UP, ...DOWN]);
  const down = new Set();
  const keyLog = [];
  let worker = null, calib = JSON.parse(localStorage.getItem("psn-calibration") || "null");
  let calibrating = null;

  const any = (codes) => codes.some((c) => down.has(c));
  function postKeys() {
    if (!worker) return;
    worker.postMessage({ type: "keys", at: performance.now(), keys: {
      left: any(LEFT), right: any(RIGHT), up: any(UP), down: any(DOWN) } });
  }
  addEventListener("keydown", (e) => {
    if (!ALL.has(e.code)) return;
    if (e.target && /^(INPUT|TEXTAREA|SELECT)$/.test(e.target.tagName)) return;
    e.preventDefault();
    if (!down.has(e.code)) {
      down.add(e.code); postKeys();
      keyLog.push([e.code, performance.timeOrigin + e.timeStamp]);  // event time, for benchmarks
      if (keyLog.length > 2000) keyLog.splice(0, 500);
    }
  });
  addEventListener("keyup", (e) => { if (down.delete(e.code)) postKeys(); });
  addEventListener("blur", () => { down.clear(); postKeys(); });

  function gamepad() {
    const pads = navigator.getGamepads ? navigator.getGamepads() : [];
    for (const p of pads) if (p && p.connected) return p;
    return null;
  }
  const clamp = (v, lo, hi) => Math.min(Math.max(Number.isFinite(v) ? v : 0, lo), hi);
  function unit(p, spec) {  // an axis through its calibrated range -> 0..1
    const v = p.axes[spec.axis];
    return v === undefined ? 0 : clamp((v - spec.min) / ((spec.max - spec.min) || 1), 0, 1);
  }
  let lastPad = "";
  function pollPad() {
    const p = gamepad();
    if (!p) return;
    if (calibrating) p.axes.forEach((v, i) => {
      const r = calibrating[i] || (calibrating[i] = { min: v, max: v, rest: v });
      r.min = Math.min(r.min, v); r.max = Math.max(r.max, v);
    });
    let c;
    if (calib) {
      const s = unit(p, calib.steer) * 2 - 1;  // axis minimum = full left = steer +1
      c = { steer: Math.abs(s) < DEAD ? 0 : -s,
            throttle: calib.throttle ? unit(p, calib.throttle) : 0,
            brake: calib.brake ? unit(p, calib.brake) : 0, device: "wheel / gamepad (calibrated)" };
    } else {
      const x = p.axes[0] || 0;
      c = { steer: Math.abs(x) < DEAD ? 0 : -x, throttle: p.buttons[7] ? p.buttons[7].value : 0,
            brake: p.buttons[6] ? p.buttons[6].value : 0, device: "gamepad: " + p.id.slice(0, 40) };
    }
    c.steer = clamp(c.steer, -1, 1); c.throttle = clamp(c.throttle, 0, 1); c.brake = clamp(c.brake, 0, 1);
    const sig = `${c.steer.toFixed(3)} ${c.throttle.toFixed(3)} ${c.brake.toFixed(3)}`;
    if (sig !== lastPad && worker) {  // only a pad that moves takes over from the keyboard
      lastPad = sig;
      worker.postMessage({ type: "pad", at: performance.now(), pad: c });
    }
  }
  setInterval(pollPad, 1000 / 60);

  function finishCalibration() {
    if (!calibrating) return null;
    const ranges = Object.entries(calibrating).map(([i, r]) => ({ axis: +i, ...r, span: r.max - r.min }))
      .filter((r) => r.span > 0.5).sort((a, b) => b.span - a.span);
    calibrating = null;
    if (!ranges.length) return null;
    // the steering axis rests near its middle; pedals rest at one end
    const steerAxis = ranges.find((r) => Math.abs(r.rest - (r.min + r.max) / 2) < 0.3 * r.span) || ranges[0];
    const pedals = ranges.filter((r) => r !== steerAxis);
    const pedal = (r) => r && { axis: r.axis, min: r.rest,
                                max: r.rest > (r.min + r.max) / 2 ? r.min : r.max };
    calib = { steer: { axis: steerAxis.axis, min: steerAxis.min, max: steerAxis.max },
              throttle: pedal(pedals[0]), brake: pedal(pedals[1]) };
    localStorage.setItem("psn-calibration", JSON.stringify(calib));
    return calib;
  }

  window.PsnInput = {
    keyLog,
    attach(w) { worker = w; postKeys(); },
    hasPad: () => !!gamepad(),
    startCalibration() { calibrating = {}; },
    finishCalibration,
    resetCalibration() { calib = null; localStorage.removeItem("psn-calibration"); },
    rawAxes() { const p = gamepad(); return p ? p.axes.map((v) => v.toFixed(2)) : []; },
    // while calibrating: the range each axis has covered so far (shown, so that a participant
    // sees the wheel and pedals register), else null
    calibrationRanges() {
      return calibrating && Object.entries(calibrating).map(([i, r]) =>
        ({ axis: +i, min: r.min, max: r.max, rest: r.rest }));
    },
    calibration: () => calib,
  };
})();
