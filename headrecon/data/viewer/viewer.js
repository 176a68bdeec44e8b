// headrecon viewer: one reconstruction drawn with plain WebGL (no library, no network).
//
// The page carries its data in <script type="application/json" id="headrecon-data">
// (headrecon/render/viewer.py writes it): vertices (V, 3) and the expression's vertices as
// base64 little-endian float32 (mm, model frame: +x the subject's left, +y up, +z where
// the face looks), faces (F, 3) as base64 uint32 (counter-clockwise from outside), std_mm
// (V,) as base64 float32, and the photos as data: URIs.
//
// Controls: drag rotates about the head, shift-drag or right-drag pans, the wheel zooms,
// a double click resets; in the uncertainty view the std under the cursor is read out. The URL's hash picks the start: #view=shading|uncertainty,
// &expression=0|1, &yaw=DEG, &pitch=DEG.
(function () {
  "use strict";

  const data = JSON.parse(document.getElementById("headrecon-data").textContent);

  function decode(b64, Type) {
    const bin = atob(b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  // Viridis as a degree-6 polynomial (Matt Zucker's fit, CC0); the shader has the same.
  const VIRIDIS = [
    [0.2777273272234177, 0.005407344544966578, 0.3340998053353061],
    [0.1050930431085774, 1.404613529898575, 1.384590162594685],
    [-0.3308618287255563, 0.214847559468213, 0.09509516302823659],
    [-4.634230498983486, -5.799100973351585, -19.33244095627987],
    [6.228269936347081, 14.17993336680509, 56.69055260068105],
    [4.776384997670288, -13.74514537774601, -65.35303263337234],
    [-5.435455855934631, 4.645852612178535, 26.3124352495832],
  ];
  function viridis(t) {
    const out = [0, 0, 0];
    for (let c = 0; c < 3; c++) {
      let v = 0;
      for (let k = VIRIDIS.length - 1; k >= 0; k--) v = v * t + VIRIDIS[k][c];
      out[c] = Math.round(255 * Math.min(1, Math.max(0, v)));
    }
    return out;
  }

  // Area-weighted vertex normals (the cross products' sum), as headrecon.mesh.vertex_normals.
  function vertexNormals(v, f) {
    const n = new Float32Array(v.length);
    for (let i = 0; i < f.length; i += 3) {
      const a = 3 * f[i], b = 3 * f[i + 1], c = 3 * f[i + 2];
      const ux = v[b] - v[a], uy = v[b + 1] - v[a + 1], uz = v[b + 2] - v[a + 2];
      const wx = v[c] - v[a], wy = v[c + 1] - v[a + 1], wz = v[c + 2] - v[a + 2];
      const nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
      for (const j of [a, b, c]) { n[j] += nx; n[j + 1] += ny; n[j + 2] += nz; }
    }
    for (let i = 0; i < n.length; i += 3) {
      const l = Math.hypot(n[i], n[i + 1], n[i + 2]) || 1;
      n[i] /= l; n[i + 1] /= l; n[i + 2] /= l;
    }
    return n;
  }

  const faces = decode(data.faces, Uint32Array);
  const shapes = { head: decode(data.vertices, Float32Array) };
  if (data.vertices_expression) shapes.expression = decode(data.vertices_expression, Float32Array);
  const nv = shapes.head.length / 3;
  const std = data.std_mm ? decode(data.std_mm, Float32Array) : new Float32Array(nv);
  const range = data.std_range || [0, 1];

  // one framing for both shapes: the neutral head's bounding box
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (let i = 0; i < shapes.head.length; i += 3) {
    for (let c = 0; c < 3; c++) {
      lo[c] = Math.min(lo[c], shapes.head[i + c]);
      hi[c] = Math.max(hi[c], shapes.head[i + c]);
    }
  }
  const centre = [0, 1, 2].map((c) => (lo[c] + hi[c]) / 2);
  const radius = Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2 || 1;
  const FOV = (30 * Math.PI) / 180;

  const hash = new URLSearchParams(location.hash.slice(1));
  const deg = (key, d) => (hash.has(key) ? (parseFloat(hash.get(key)) * Math.PI) / 180 : d);
  const home = { yaw: deg("yaw", -0.5), pitch: deg("pitch", 0.12), pan: [0, 0],
                 dist: radius / Math.sin(FOV / 2) * 1.05 };
  const cam = { ...home, pan: [0, 0] };

  const ui = {
    canvas: document.getElementById("view"),
    expression: document.getElementById("expression"),
    views: document.querySelectorAll("input[name=view]"),
    bar: document.getElementById("scale"),
    barCanvas: document.getElementById("scale-bar"),
    photo: document.getElementById("photo"),
    photos: document.querySelectorAll("input[name=photo]"),
    reset: document.getElementById("reset"),
    message: document.getElementById("message"),
    probe: document.getElementById("probe"),
  };
  const probeHint = ui.probe.textContent;
  if (!data.vertices_expression) ui.expression.disabled = true;
  if (!data.std_mm) {
    for (const r of ui.views) if (r.value === "uncertainty") r.disabled = true;
  }
  const want = hash.get("view") || (data.std_mm ? "uncertainty" : "shading");
  for (const r of ui.views) r.checked = r.value === want && !r.disabled;
  ui.expression.checked = hash.get("expression") === "1" && !ui.expression.disabled;

  // the scale bar: the colour map from std_range[0] to std_range[1], mm
  (function drawScale() {
    const c = ui.barCanvas, g = c.getContext("2d");
    const img = g.createImageData(c.width, c.height);
    for (let x = 0; x < c.width; x++) {
      const rgb = viridis(x / (c.width - 1));
      for (let y = 0; y < c.height; y++) {
        const o = 4 * (y * c.width + x);
        img.data.set([rgb[0], rgb[1], rgb[2], 255], o);
      }
    }
    g.putImageData(img, 0, 0);
    const fmt = (v) => v.toFixed(v < 10 ? 1 : 0);
    document.getElementById("scale-lo").textContent = fmt(range[0]);
    document.getElementById("scale-mid").textContent = fmt((range[0] + range[1]) / 2);
    document.getElementById("scale-hi").textContent =
      (data.std_clipped ? "≥ " : "") + fmt(range[1]) + " mm";
  })();

  // photo / overlay
  function showPhoto() {
    for (const r of ui.photos) if (r.checked) ui.photo.src = data.images[r.value];
  }
  for (const r of ui.photos) r.addEventListener("change", showPhoto);
  if (ui.photos.length) showPhoto();

  const opts = { antialias: true, preserveDrawingBuffer: true };
  let gl = ui.canvas.getContext("webgl2", opts);
  if (!gl) {
    gl = ui.canvas.getContext("webgl", opts) || ui.canvas.getContext("experimental-webgl", opts);
    if (gl && !gl.getExtension("OES_element_index_uint")) gl = null;  // uint32 faces
  }
  if (!gl) {
    ui.message.textContent = "This browser cannot draw WebGL: the head is in head.obj / head.ply.";
    ui.message.hidden = false;
    return;
  }

  const VS = `
    attribute vec3 aPos; attribute vec3 aNor; attribute float aStd;
    uniform mat4 uView; uniform mat3 uNormal; uniform mat4 uProj;
    varying vec3 vNor; varying vec3 vEye; varying float vStd;
    void main() {
      vec4 e = uView * vec4(aPos, 1.0);
      vEye = e.xyz; vNor = uNormal * aNor; vStd = aStd;
      gl_Position = uProj * e;
    }`;
  const FS = `
    precision highp float;
    varying vec3 vNor; varying vec3 vEye; varying float vStd;
    uniform int uMode; uniform vec2 uRange; uniform vec3 uBase;
    vec3 viridis(float t) {
      const vec3 c0 = vec3(${VIRIDIS[0].join(",")});
      const vec3 c1 = vec3(${VIRIDIS[1].join(",")});
      const vec3 c2 = vec3(${VIRIDIS[2].join(",")});
      const vec3 c3 = vec3(${VIRIDIS[3].join(",")});
      const vec3 c4 = vec3(${VIRIDIS[4].join(",")});
      const vec3 c5 = vec3(${VIRIDIS[5].join(",")});
      const vec3 c6 = vec3(${VIRIDIS[6].join(",")});
      return c0 + t * (c1 + t * (c2 + t * (c3 + t * (c4 + t * (c5 + t * c6)))));
    }
    void main() {
      vec3 n = normalize(vNor);
      if (!gl_FrontFacing) n = -n;
      vec3 v = normalize(-vEye);
      vec3 l = normalize(vec3(0.35, 0.45, 1.0));   // a light beside the eye
      float d = max(dot(n, l), 0.0);
      float s = pow(max(dot(n, normalize(l + v)), 0.0), 40.0);
      vec3 c;
      if (uMode == 1) {
        float t = clamp((vStd - uRange.x) / max(uRange.y - uRange.x, 1e-6), 0.0, 1.0);
        c = clamp(viridis(t), 0.0, 1.0) * (0.6 + 0.4 * d) + 0.05 * s;
      } else {
        c = uBase * (0.3 + 0.7 * d) + 0.12 * s;
      }
      gl_FragColor = vec4(c, 1.0);
    }`;

  function shader(type, src) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }
  const prog = gl.createProgram();
  gl.attachShader(prog, shader(gl.VERTEX_SHADER, VS));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER, FS));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
  gl.useProgram(prog);
  const loc = {};
  for (const a of ["aPos", "aNor", "aStd"]) loc[a] = gl.getAttribLocation(prog, a);
  for (const u of ["uView", "uNormal", "uProj", "uMode", "uRange", "uBase"]) {
    loc[u] = gl.getUniformLocation(prog, u);
  }

  function buffer(target, array) {
    const b = gl.createBuffer();
    gl.bindBuffer(target, b);
    gl.bufferData(target, array, gl.STATIC_DRAW);
    return b;
  }
  const buffers = {};
  for (const key of Object.keys(shapes)) {
    buffers[key] = { pos: buffer(gl.ARRAY_BUFFER, shapes[key]),
                     nor: buffer(gl.ARRAY_BUFFER, vertexNormals(shapes[key], faces)) };
  }
  const stdBuf = buffer(gl.ARRAY_BUFFER, std);
  buffer(gl.ELEMENT_ARRAY_BUFFER, faces);
  function attrib(name, buf, size) {
    if (loc[name] < 0) return;  // optimised away
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.enableVertexAttribArray(loc[name]);
    gl.vertexAttribPointer(loc[name], size, gl.FLOAT, false, 0, 0);
  }
  gl.enable(gl.DEPTH_TEST);
  gl.clearColor(0.91, 0.92, 0.93, 1.0);

  // column-major 4x4 matrices
  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1,
            0, 0, 2 * far * near * nf, 0];
  }
  // view = T(pan, -dist) · Rx(pitch) · Ry(yaw) · T(-centre): the camera on +z looks down
  // -z with +y up, so yaw 0 pitch 0 sees the face.
  function view() {
    const cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw);
    const cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch);
    const r = [cy, 0, sy, sp * sy, cp, -sp * cy, -cp * sy, sp, cp * cy];  // Rx·Ry, by rows
    const t = [0, 1, 2].map((i) => -(r[3 * i] * centre[0] + r[3 * i + 1] * centre[1] +
                                     r[3 * i + 2] * centre[2]));
    t[0] += cam.pan[0]; t[1] += cam.pan[1]; t[2] -= cam.dist;
    const m4 = [r[0], r[3], r[6], 0, r[1], r[4], r[7], 0, r[2], r[5], r[8], 0,
                t[0], t[1], t[2], 1];
    const m3 = [r[0], r[3], r[6], r[1], r[4], r[7], r[2], r[5], r[8]];
    return [m4, m3];
  }

  let last = null;  // the shape and matrices of the last frame drawn

  // The vertex under a point of the canvas (CSS px from its top-left corner): of the
  // vertices drawn within PROBE_PX of it, the nearest to the camera (-1: none).
  const PROBE_PX = 6;
  function probeAt(px, py) {
    if (!last) return -1;
    const v = shapes[last.key], m = last.view, p = last.proj;
    const w = ui.canvas.clientWidth, h = ui.canvas.clientHeight;
    let best = -1, bestDepth = Infinity;
    for (let i = 0; i < v.length; i += 3) {
      const x = v[i], y = v[i + 1], z = v[i + 2];
      const ex = m[0] * x + m[4] * y + m[8] * z + m[12];
      const ey = m[1] * x + m[5] * y + m[9] * z + m[13];
      const depth = -(m[2] * x + m[6] * y + m[10] * z + m[14]);  // clip w
      if (depth <= 0) continue;
      const sx = (0.5 + 0.5 * (p[0] * ex) / depth) * w;
      const sy = (0.5 - 0.5 * (p[5] * ey) / depth) * h;
      if ((sx - px) ** 2 + (sy - py) ** 2 <= PROBE_PX ** 2 && depth < bestDepth) {
        best = i / 3;
        bestDepth = depth;
      }
    }
    return best;
  }
  // for scripts (and tests): {vertex, std_mm} under a canvas point, or null
  window.headrecon = {
    probe(px, py) {
      const i = probeAt(px, py);
      return i < 0 ? null : { vertex: i, std_mm: data.std_mm ? std[i] : null };
    },
  };

  function draw() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(ui.canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(ui.canvas.clientHeight * dpr));
    if (ui.canvas.width !== w || ui.canvas.height !== h) {
      ui.canvas.width = w;
      ui.canvas.height = h;
    }
    gl.viewport(0, 0, w, h);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    const key = ui.expression.checked && shapes.expression ? "expression" : "head";
    const mode = [...ui.views].some((r) => r.checked && r.value === "uncertainty") ? 1 : 0;
    ui.bar.hidden = mode !== 1;
    const [m4, m3] = view();
    const near = Math.max(cam.dist - 3 * radius, cam.dist * 0.02);
    const proj = perspective(FOV, w / h, near, cam.dist + 3 * radius);
    last = { key, view: m4, proj };
    gl.uniformMatrix4fv(loc.uView, false, m4);
    gl.uniformMatrix3fv(loc.uNormal, false, m3);
    gl.uniformMatrix4fv(loc.uProj, false, proj);
    gl.uniform1i(loc.uMode, mode);
    gl.uniform2f(loc.uRange, range[0], range[1]);
    gl.uniform3f(loc.uBase, 0.78, 0.62, 0.52);
    attrib("aPos", buffers[key].pos, 3);
    attrib("aNor", buffers[key].nor, 3);
    attrib("aStd", stdBuf, 1);
    gl.drawElements(gl.TRIANGLES, faces.length, gl.UNSIGNED_INT, 0);
  }
  let queued = false;
  function redraw() {
    if (queued) return;
    queued = true;
    requestAnimationFrame(() => { queued = false; draw(); });
  }

  // orbit, pan, zoom
  let drag = null;
  ui.canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  ui.canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2 };
    ui.canvas.setPointerCapture(e.pointerId);
  });
  ui.canvas.addEventListener("pointermove", (e) => {
    if (!drag) {
      if (data.std_mm && !ui.bar.hidden) {
        const r = ui.canvas.getBoundingClientRect();
        const i = probeAt(e.clientX - r.left, e.clientY - r.top);
        ui.probe.textContent = i < 0 ? probeHint : `under the cursor: ${std[i].toFixed(1)} mm`;
      }
      return;
    }
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX;
    drag.y = e.clientY;
    if (drag.pan) {
      const mmPerPx = (2 * cam.dist * Math.tan(FOV / 2)) / ui.canvas.clientHeight;
      cam.pan[0] += dx * mmPerPx;
      cam.pan[1] -= dy * mmPerPx;
    } else {
      cam.yaw += dx * 0.01;
      cam.pitch = Math.max(-1.55, Math.min(1.55, cam.pitch + dy * 0.01));
    }
    redraw();
  });
  ui.canvas.addEventListener("pointerup", () => { drag = null; });
  ui.canvas.addEventListener("pointerleave", () => { ui.probe.textContent = probeHint; });
  ui.canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    cam.dist = Math.max(0.3 * radius, Math.min(20 * radius, cam.dist * Math.exp(e.deltaY * 0.001)));
    redraw();
  }, { passive: false });
  function reset() { Object.assign(cam, home, { pan: [0, 0] }); redraw(); }
  ui.canvas.addEventListener("dblclick", reset);
  ui.reset.addEventListener("click", reset);
  ui.expression.addEventListener("change", redraw);
  for (const r of ui.views) r.addEventListener("change", redraw);
  window.addEventListener("resize", redraw);

  draw();  // now, not on the next frame: a headless screenshot sees it
  document.body.dataset.drawn = "1";
})();
