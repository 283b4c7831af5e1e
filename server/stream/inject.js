// Injected by server/stream/proxy.py into viser's page, before viser's own script runs.
// 1. Keys never reach viser (it moves its camera on WASD/arrows/QE): every key event is stopped
//    at the window's capture phase, ahead of viser's document listeners, and handed to the
//    embedding page, which owns the controls.
// 2. viser retries a lost connection only while document.hasFocus(); our view never has focus,
//    so it is told it does (the page also reloads a stalled view: web/static/js/view.js).
// 3. The newest car pose (hidden node /psn_pose: x, y, yaw) and its tag (/psn_tag: seq, tick,
//    t) are read from viser's decoded message batches (the worker posts them to the page) and published as window.__psnView and as a
//    "psn-pose" event on the embedding <iframe> element.
(function () {
  "use strict";
  var POSE = "/psn_pose", TAG = "/psn_tag";
  var embedder = null;
  try { embedder = window.frameElement; } catch (e) { embedder = null; }

  function forwardKey(ev) {
    ev.stopImmediatePropagation();
    if (!embedder) return;
    try {
      window.parent.document.dispatchEvent(new KeyboardEvent(ev.type, {
        key: ev.key, code: ev.code, repeat: ev.repeat, bubbles: true, cancelable: true,
        shiftKey: ev.shiftKey, ctrlKey: ev.ctrlKey, altKey: ev.altKey, metaKey: ev.metaKey,
      }));
    } catch (e) { /* a cross-origin parent: nothing to hand the key to */ }
  }
  window.addEventListener("keydown", forwardKey, true);
  window.addEventListener("keyup", forwardKey, true);
  window.addEventListener("keypress", function (ev) { ev.stopImmediatePropagation(); }, true);

  Document.prototype.hasFocus = function () { return true; };

  var state = window.__psnView = {
    connected: false, connects: 0, batches: 0, poses: 0,
    pose: { x: NaN, y: NaN, yaw: NaN },
    latest: null, // {x, y, yaw, seq, tick, serverT, receivedAt, deliveredAt} of the newest batch
  };
  function emit(type, detail) {
    if (!embedder) return;
    try { embedder.dispatchEvent(new CustomEvent(type, { detail: detail })); } catch (e) {}
  }
  function inspect(data) {
    if (!data || typeof data !== "object") return;
    if (data.type === "connected") {
      state.connected = true; state.connects += 1; emit("psn-view-status", { connected: true });
      return;
    }
    if (data.type === "closed") {
      state.connected = false; emit("psn-view-status", { connected: false });
      return;
    }
    if (data.type !== "message_batch") return;
    state.batches += 1;
    var tag = null, moved = false, msgs = data.messages || [];
    for (var i = 0; i < msgs.length; i++) {
      var m = msgs[i];
      if (m.type !== "SetPositionMessage") continue;
      if (m.name === POSE) {
        state.pose.x = m.position[0]; state.pose.y = m.position[1]; state.pose.yaw = m.position[2];
        moved = true;
      } else if (m.name === TAG) tag = m.position;
    }
    if (tag === null) return;
    state.poses += 1;
    state.latest = {
      x: state.pose.x, y: state.pose.y, yaw: state.pose.yaw, moved: moved,
      seq: tag[0], tick: tag[1], serverT: tag[2],
      receivedAt: data.psnAt || performance.timeOrigin + performance.now(),
      deliveredAt: performance.timeOrigin + performance.now(),
    };
    emit("psn-pose", state.latest);
  }

  // The worker's own clock on each decoded batch (`psnAt`): when the browser had the pose off
  // the network, before the page's main thread (busy rendering) gets round to it. viser's worker
  // script is loaded by a small one that wraps its postMessage first. It must load viser's
  // synchronously: the page posts to the worker at once, and a message that arrives before
  // viser's handler is set is dropped (a dynamic import() lost it about one load in ten, and
  // the view never connected). So static imports for a module worker, importScripts otherwise.
  function blobUrl(code) {
    return URL.createObjectURL(new Blob([code], { type: "text/javascript" }));
  }
  function stamped(url, options) {
    try {
      var src = JSON.stringify(new URL(String(url), location.href).href);
      var wrap = "var psnPost = self.postMessage.bind(self);" +
        "self.postMessage = function (m, t) { if (m && m.type === 'message_batch') " +
        "m.psnAt = performance.timeOrigin + performance.now(); return psnPost(m, t); };\n";
      if (options && options.type === "module") {
        // Static imports run in order, both before the worker takes its first message.
        return blobUrl("import " + JSON.stringify(blobUrl(wrap)) + ";\nimport " + src + ";\n");
      }
      return blobUrl(wrap + "importScripts(" + src + ");\n");
    } catch (e) { return url; }
  }

  // viser's WebSocket lives in a Worker that posts decoded batches to the page through
  // `worker.onmessage`; wrap that setter to look at each batch before viser applies it.
  var NativeWorker = window.Worker;
  if (NativeWorker) {
    var desc = Object.getOwnPropertyDescriptor(NativeWorker.prototype, "onmessage");
  }
  if (NativeWorker && desc && desc.get && desc.set) {
    var HookedWorker = function (url, options) {
      var w = new NativeWorker(stamped(url, options), options);
      Object.defineProperty(w, "onmessage", {
        configurable: true,
        get: function () { return desc.get.call(w); },
        set: function (fn) {
          desc.set.call(w, function (ev) {
            try { inspect(ev.data); } catch (e) { /* never break viser */ }
            return fn ? fn.call(w, ev) : undefined;
          });
        },
      });
      return w;
    };
    HookedWorker.prototype = NativeWorker.prototype;
    window.Worker = HookedWorker;
  }
})();
