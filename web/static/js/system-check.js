// The system check before consent ends: can this machine show the study?
//
//   PsnSystemCheck.run({ renderS: 3, dpr: null, ping: () => Promise<ms | null>,
//                        pings: 5 }) -> Promise<report>
//
// report = {webgl, renderer, render_s, frames, fps_median, fps_p5, canvas_w, canvas_h,
//           window_w, window_h, dpr, rtt_ms, rtt_ms_max, rtt_n, gamepads, user_agent}
// (the server's schema: server/study/client_conditions.py SystemCheckReport; it holds the
// report to the protocol's thresholds).
//
// The render test draws a scene like the study's view (a ground grid, a few hundred lit,
// moving boxes, fog) into a canvas covering the whole window at the view's resolution (the
// window times its device-pixel ratio, or the page's ?dpr), for `renderS` seconds, and reads
// one pixel back every frame: that waits for the frame to be drawn, so the frame rate is the
// machine's drawing rate, not only the display's refresh. fps = 1000 / frame interval; the
// median and the 5th percentile over the frames after the first few (shader compilation).
(function () {
  "use strict";

  function quantile(sorted, q) {
    if (!sorted.length) return null;
    var pos = (sorted.length - 1) * q, lo = Math.floor(pos), hi = Math.ceil(pos);
    return sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo);
  }

  var VS = "attribute vec3 p; attribute vec3 n; attribute float k; uniform mat4 m; uniform float t;" +
    "varying vec3 vn; varying float vd; varying float vk;" +
    "void main() { float a = t * (0.3 + 0.1 * mod(k, 7.0)); vec3 q = p;" +
    " if (k > 0.0) { q.y += 0.5 * sin(a + k); }" +
    " vn = n; vk = k; vec4 c = m * vec4(q, 1.0); vd = c.w; gl_Position = c; }";
  // Per pixel: a sun and 8 coloured lights with specular terms, like the study view's
  // physically based materials cost per pixel (a software renderer pays for every one).
  var FS = "precision mediump float; varying vec3 vn; varying float vd; varying float vk;" +
    "void main() { vec3 n = normalize(vn); vec3 l = normalize(vec3(0.4, 1.0, 0.3));" +
    " vec3 base = vk > 0.0 ? vec3(0.55 + 0.4 * fract(vk * 0.37), 0.35, 0.3) : vec3(0.35, 0.5, 0.3);" +
    " vec3 c = base * (max(dot(n, l), 0.0) * 0.8 + 0.2);" +
    " for (int i = 0; i < 8; i++) { float a = float(i) * 0.785;" +
    "  vec3 li = normalize(vec3(cos(a), 0.6, sin(a))); vec3 h = normalize(li + vec3(0.0, 0.0, 1.0));" +
    "  c += 0.04 * base * max(dot(n, li), 0.0) + 0.03 * pow(max(dot(n, h), 0.0), 16.0); }" +
    " float f = clamp(vd / 140.0, 0.0, 1.0);" +
    " gl_FragColor = vec4(mix(c, vec3(0.7, 0.8, 0.9), f), 1.0); }";

  function scene(gl) {  // ground (k = 0) and 400 boxes (k = 1..400), as one triangle list
    var pos = [], nor = [], key = [];
    function quad(a, b, c, d, nx, ny, nz, k) {
      [a, b, c, a, c, d].forEach(function (v) { pos.push(v[0], v[1], v[2]); nor.push(nx, ny, nz); key.push(k); });
    }
    quad([-200, 0, -200], [200, 0, -200], [200, 0, 200], [-200, 0, 200], 0, 1, 0, 0);
    for (var k = 1; k <= 400; k++) {
      var x = ((k * 37) % 40 - 20) * 4, z = (Math.floor(k / 20) - 10) * 6, s = 0.8 + (k % 3) * 0.4;
      var x0 = x - s, x1 = x + s, y0 = 0, y1 = 2 * s, z0 = z - s, z1 = z + s;
      quad([x0, y1, z0], [x1, y1, z0], [x1, y1, z1], [x0, y1, z1], 0, 1, 0, k);
      quad([x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1], 0, 0, 1, k);
      quad([x0, y0, z0], [x0, y1, z0], [x1, y1, z0], [x1, y0, z0], 0, 0, -1, k);
      quad([x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1], 1, 0, 0, k);
      quad([x0, y0, z0], [x0, y0, z1], [x0, y1, z1], [x0, y1, z0], -1, 0, 0, k);
    }
    function buf(data, loc, size) {
      var b = gl.createBuffer();
      gl.bindBuffer(gl.ARRAY_BUFFER, b);
      gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(data), gl.STATIC_DRAW);
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, size, gl.FLOAT, false, 0, 0);
    }
    var prog = gl.createProgram();
    [[gl.VERTEX_SHADER, VS], [gl.FRAGMENT_SHADER, FS]].forEach(function (s) {
      var sh = gl.createShader(s[0]); gl.shaderSource(sh, s[1]); gl.compileShader(sh);
      gl.attachShader(prog, sh);
    });
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) return null;
    gl.useProgram(prog);
    buf(pos, gl.getAttribLocation(prog, "p"), 3);
    buf(nor, gl.getAttribLocation(prog, "n"), 3);
    buf(key, gl.getAttribLocation(prog, "k"), 1);
    return { prog: prog, count: pos.length / 3, m: gl.getUniformLocation(prog, "m"),
             t: gl.getUniformLocation(prog, "t") };
  }

  function camera(t, aspect) {  // perspective x look-at, column-major, a slow orbit
    var f = 1 / Math.tan(0.5), near = 0.5, far = 400;
    var ex = Math.sin(t * 0.2) * 60, ey = 12, ez = Math.cos(t * 0.2) * 60;
    var zx = ex, zy = ey - 2, zz = ez, zl = Math.hypot(zx, zy, zz);
    zx /= zl; zy /= zl; zz /= zl;
    var xx = zz, xz = -zx, xl = Math.hypot(xx, xz); xx /= xl; xz /= xl;  // up x z
    var yx = zy * xz, yy = zz * xx - zx * xz, yz = -zy * xx;
    var v = [xx, yx, zx, 0, 0, yy, zy, 0, xz, yz, zz, 0,
             -(xx * ex + xz * ez), -(yx * ex + yy * ey + yz * ez), -(zx * ex + zy * ey + zz * ez), 1];
    var p = [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1,
             0, 0, 2 * far * near / (near - far), 0];
    var out = new Float32Array(16);
    for (var c = 0; c < 4; c++) for (var r = 0; r < 4; r++) {
      var s = 0;
      for (var k = 0; k < 4; k++) s += p[k * 4 + r] * v[c * 4 + k];
      out[c * 4 + r] = s;
    }
    return out;
  }

  function renderTest(seconds, dpr) {
    return new Promise(function (resolve) {
      var ratio = dpr || window.devicePixelRatio || 1;
      var canvas = document.createElement("canvas");
      canvas.className = "psn-render-test";
      canvas.setAttribute("aria-hidden", "true");
      canvas.style.cssText = "position:fixed;inset:0;width:100vw;height:100vh;z-index:5;";
      canvas.width = Math.round(innerWidth * ratio); canvas.height = Math.round(innerHeight * ratio);
      document.body.appendChild(canvas);
      var gl = null;
      try { gl = canvas.getContext("webgl", { antialias: true }) ||
                 canvas.getContext("experimental-webgl"); } catch (e) { gl = null; }
      var out = { webgl: !!gl, renderer: null, render_s: 0, frames: 0, fps_median: null,
                  fps_p5: null, canvas_w: canvas.width, canvas_h: canvas.height, dpr: ratio };
      var sc = gl && scene(gl);
      if (!sc) { canvas.remove(); out.webgl = !!gl && out.webgl; resolve(out); return; }
      try {
        var ext = gl.getExtension("WEBGL_debug_renderer_info");
        out.renderer = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER)).slice(0, 200);
      } catch (e) { out.renderer = null; }
      gl.enable(gl.DEPTH_TEST);
      gl.viewport(0, 0, canvas.width, canvas.height);
      var px = new Uint8Array(4), t0 = performance.now(), last = null, intervals = [];
      function frame(now) {
        var t = (now - t0) / 1000;
        gl.clearColor(0.7, 0.8, 0.9, 1);
        gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
        gl.uniformMatrix4fv(sc.m, false, camera(t, canvas.width / canvas.height));
        gl.uniform1f(sc.t, t);
        gl.drawArrays(gl.TRIANGLES, 0, sc.count);
        gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);  // wait for the frame
        if (last !== null) intervals.push(now - last);
        last = now;
        if (t < seconds) { requestAnimationFrame(frame); return; }
        canvas.remove();
        var lose = gl.getExtension("WEBGL_lose_context");
        if (lose) lose.loseContext();  // give the GPU back before the study's view starts
        var fps = intervals.slice(Math.min(5, Math.floor(intervals.length / 4)))
          .filter(function (d) { return d > 0; }).map(function (d) { return 1000 / d; })
          .sort(function (a, b) { return a - b; });
        out.render_s = Math.round(t * 100) / 100;
        out.frames = intervals.length + 1;
        out.fps_median = fps.length ? Math.round(quantile(fps, 0.5) * 10) / 10 : null;
        out.fps_p5 = fps.length ? Math.round(quantile(fps, 0.05) * 10) / 10 : null;
        resolve(out);
      }
      requestAnimationFrame(frame);
    });
  }

  async function rtt(ping, n) {
    var times = [];
    for (var i = 0; i < n; i++) {
      var ms = await ping();
      if (ms !== null && Number.isFinite(ms)) times.push(ms);
    }
    times.sort(function (a, b) { return a - b; });
    return { rtt_ms: times.length ? Math.round(quantile(times, 0.5) * 10) / 10 : null,
             rtt_ms_max: times.length ? Math.round(times[times.length - 1] * 10) / 10 : null,
             rtt_n: times.length };
  }

  function gamepads() {
    var pads = [];
    try { pads = navigator.getGamepads ? Array.from(navigator.getGamepads()) : []; } catch (e) { pads = []; }
    return pads.filter(function (p) { return p && p.connected; })
      .map(function (p) { return String(p.id).slice(0, 100); }).slice(0, 8);
  }

  async function run(opts) {
    var o = Object.assign({ renderS: 3, dpr: null, pings: 5, ping: null }, opts || {});
    var render = await renderTest(o.renderS, o.dpr);
    var net = o.ping ? await rtt(o.ping, o.pings) : { rtt_ms: null, rtt_ms_max: null, rtt_n: 0 };
    return Object.assign(render, net, {
      window_w: Math.round(innerWidth), window_h: Math.round(innerHeight),
      gamepads: gamepads(), user_agent: navigator.userAgent.slice(0, 512),
    });
  }

  window.PsnSystemCheck = { run: run, quantile: quantile };
})();
