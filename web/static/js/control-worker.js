// The control loop, in a Web Worker so that its 60 Hz cadence never waits for the page's main
// thread (which also runs the 3D view). The page posts key and gamepad states as they change;
// this worker turns them into {steer, throttle, brake}, owns the control WebSocket, and sends
// {type: "control", seq, t, steer, throttle, brake} every tick while driving, and the page's
// heartbeat {type: "heartbeat", visible, focused, responsive, view} every 250 ms.
"use strict";
const HZ = 60;
const STEER_RATE = 2.5;   // keyboard: full lock in 0.4 s
const CENTER_RATE = 4.0;  // keyboard: back to centre in 0.25 s
let keys = { left: false, right: false, up: false, down: false };
let pad = null, padAt = 0, keyAt = 0;
let steer = 0, last = performance.now(), seq = 0;
let ws = null, url = null, driving = false, reconnects = 0, closedByPage = false;

function now() { return performance.timeOrigin + performance.now(); }

function control() {
  const t = performance.now(), dt = Math.min((t - last) / 1000, 0.1);
  last = t;
  if (pad && padAt > keyAt) {
    return { steer: pad.steer, throttle: pad.throttle, brake: pad.brake, device: pad.device };
  }
  const target = (keys.left ? 1 : 0) - (keys.right ? 1 : 0);
  // counter-steering uses both rates, as a real wheel is released and turned at once
  const rate = target !== 0 && steer * target < 0 ? STEER_RATE + CENTER_RATE : STEER_RATE;
  if (target !== 0) steer += Math.sign(target - steer) * Math.min(rate * dt, Math.abs(target - steer));
  else steer -= Math.sign(steer) * Math.min(CENTER_RATE * dt, Math.abs(steer));
  return { steer, throttle: keys.up ? 1 : 0, brake: keys.down ? 1 : 0, device: "keyboard" };
}

function open() {
  ws = new WebSocket(url);
  ws.onopen = () => { reconnects = 0; postMessage({ type: "open" }); };
  ws.onmessage = (ev) => postMessage({ type: "message", data: ev.data });
  ws.onclose = (ev) => {
    postMessage({ type: "close", code: ev.code });
    if (closedByPage || ev.code === 4404 || ev.code === 4409) return;
    setTimeout(open, Math.min(250 * 2 ** reconnects++, 3000));
  };
}

function send(c) {
  const msg = { type: "control", seq: seq++, t: now(), steer: c.steer, throttle: c.throttle,
                brake: c.brake };
  ws.send(JSON.stringify(msg));
  postMessage({ type: "sent", seq: msg.seq, t: msg.t, c });
}

// The heartbeat goes from here, not the page's thread, so that a page busy rendering (or
// loading the view) is not taken for a frozen tab; a frozen tab freezes this worker too. The
// page posts its state every 250 ms and on changes; a page thread silent for PAGE_STALL_MS
// (frozen or hung: its keys may be stuck) is reported unresponsive, which holds the trial.
const PAGE_STALL_MS = 2000;
let page = null, pageAt = 0;
function heartbeat() {
  if (!page || !ws || ws.readyState !== WebSocket.OPEN) return;
  ws.send(JSON.stringify({ type: "heartbeat", visible: page.visible, focused: page.focused,
                           responsive: performance.now() - pageAt < PAGE_STALL_MS,
                           view: page.view }));
}

const live = () => driving && ws && ws.readyState === WebSocket.OPEN;
let tick = 0;
setInterval(() => {
  const c = control();
  if (live()) send(c);
  else {
    // driving with the connection down: a control the server never gets (client conditions)
    if (driving) postMessage({ type: "unsent" });
    if (tick % 2 === 0) postMessage({ type: "preview", c });  // the controls check's readout
  }
  if (++tick % (HZ / 4) === 0) heartbeat();
}, 1000 / HZ);

onmessage = (e) => {
  const m = e.data;
  if (m.type === "connect") { url = m.url; closedByPage = false; open(); }
  // A change of input goes out at once, not at the next tick: a key press reaches the
  // simulation up to one send period sooner.
  else if (m.type === "keys") { keys = m.keys; keyAt = m.at; if (live()) send(control()); }
  else if (m.type === "pad") { pad = m.pad; padAt = m.at; }
  else if (m.type === "drive") { driving = !!m.on; }
  else if (m.type === "page") {  // the page's state: a change goes out at once
    const changed = !page || page.visible !== m.visible || page.focused !== m.focused ||
      page.view !== m.view;
    page = { visible: m.visible, focused: m.focused, view: m.view }; pageAt = performance.now();
    if (changed) heartbeat();
  }
  else if (m.type === "send" && ws && ws.readyState === WebSocket.OPEN) { ws.send(m.data); }
  else if (m.type === "close" && ws) { closedByPage = true; driving = false; ws.close(1000, "page left"); }
};
