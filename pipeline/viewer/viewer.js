// Kiln viewer: the page. Loads the scene (model A, "bakedsdf-sg": per-vertex spherical
// Gaussians; model B, "bog-triplane-sg": triplane + voxel textures, see textures.js), uploads
// its buffers and textures, draws it each frame (no AA, or TAA, see taa.js), shows a readout
// (frame time, model, bytes on the GPU), and takes its settings from the URL's query or
// #fragment:
//   ?scene=URL        the .glb or .glb.gz (default ../scene.glb.gz, beside export/viewer/)
//   &camera=K|NAME|{json}   start at training camera K or NAME, or at a camera given as JSON
//                     {fx, fy, cx, cy, width, height, c2w: 3 rows of 4} (OpenCV, scene units)
//   &aa=taa|off       anti-aliasing (default taa)
//   &mode=full|diffuse|specular|normals   what to draw (debug modes)
//   &loop=0           no animation loop: a script drives frames through window.kiln
//   &hud=0            no overlay
//   &shader=plain     the diffuse vertex colour only, as a generic glTF viewer draws it (the
//                     peer of `kiln bench viewer`)
// Keys: drag / WASD QE / arrows move, F orbit <-> fly, [ ] training cameras, 1-4 modes,
// T anti-aliasing, H help.
(function (Kiln) {
  "use strict";
  const M = Kiln.math;
  const S = Kiln.shaders;
  const TEXTURED = "bog-triplane-sg";

  function compile(gl, vertexSource, fragmentSource) {
    const program = gl.createProgram();
    for (const [type, source] of [[gl.VERTEX_SHADER, vertexSource], [gl.FRAGMENT_SHADER, fragmentSource]]) {
      const shader = gl.createShader(type);
      gl.shaderSource(shader, source);
      gl.compileShader(shader);
      if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(`shader: ${gl.getShaderInfoLog(shader)}`);
      gl.attachShader(program, shader);
    }
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(`program: ${gl.getProgramInfoLog(program)}`);
    const uniforms = {};
    const count = gl.getProgramParameter(program, gl.ACTIVE_UNIFORMS);
    for (let i = 0; i < count; i++) {
      const name = gl.getActiveUniform(program, i).name;
      uniforms[name] = gl.getUniformLocation(program, name);
    }
    return { handle: program, uniforms };
  }

  // Settings from the query and the fragment (the fragment wins): a presigned object-storage
  // link cannot take query parameters it was not signed with, but a #fragment is never sent.
  function parseOptions(search, hash) {
    const params = new URLSearchParams(search);
    for (const [key, value] of new URLSearchParams((hash || "").replace(/^#/, ""))) params.set(key, value);
    return {
      scene: params.get("scene") || "../scene.glb.gz",
      camera: params.get("camera"),
      aa: params.get("aa") === "off" ? "off" : "taa",
      mode: S.MODES[params.get("mode")] !== undefined ? params.get("mode") : "full",
      loop: params.get("loop") !== "0",
      hud: params.get("hud") !== "0",
      shader: params.get("shader") === "plain" ? "plain" : "sg",
    };
  }

  class Viewer {
    constructor(canvas, options) {
      this.canvas = canvas;
      this.options = options;
      this.error = null;
      this.loaded = false;
      this.frameIndex = 0;
      this.previousClip = null;
      this.frameMs = 0;
      this.cpuMs = 0;
      this.cameraName = "";
      const gl = canvas.getContext("webgl2", { antialias: false, alpha: false, depth: false, preserveDrawingBuffer: false });
      if (!gl) throw new Error("this browser has no WebGL2");
      this.gl = gl;
      this.ready = this._load().catch((error) => {
        this.error = error.message;
        this._say(`Could not show the scene: ${error.message}`, true);
        throw error;
      });
    }

    async _load() {
      this._say("loading scene…");
      const scene = await Kiln.glb.loadScene(this.options.scene, (got, total) =>
        this._say(`loading scene… ${(got / 1e6).toFixed(1)}${total ? ` / ${(total / 1e6).toFixed(1)}` : ""} MB`),
      );
      this.scene = scene;
      if (scene.kiln.format === TEXTURED) {
        this._say("decoding textures…");
        this.textures = await Kiln.textures.loadTextures(this.gl, scene);
      }
      this._upload(scene);
      const bounds = scene.kiln.bounds;
      this.centre = M.scale(M.add(bounds.min, bounds.max), 0.5);
      this.radius = 0.5 * M.length(M.sub(bounds.max, bounds.min));
      this.clear = (scene.kiln.clear_color || [0, 0, 0]).map((c) => c / 255);
      this.controls = new Kiln.CameraControls(this.canvas, { up: Kiln.sceneUp(scene.cameras), centre: this.centre, radius: this.radius });
      if (this.options.camera !== null) this.setCamera(this._namedCamera(this.options.camera));
      else if (scene.cameras.length) this.setCamera(0);
      this.loaded = true;
      this._say("");
      if (this.options.loop) this._loop();
      return this;
    }

    _upload(scene) {
      const gl = this.gl;
      let bufferBytes = 0;
      const buffers = scene.views.map((view) => {
        if (view.target !== gl.ARRAY_BUFFER && view.target !== gl.ELEMENT_ARRAY_BUFFER) return null;
        const buffer = gl.createBuffer();
        gl.bindBuffer(view.target, buffer);
        gl.bufferData(view.target, view.bytes, gl.STATIC_DRAW);
        bufferBytes += view.bytes.length;
        return buffer;
      });
      const [low, high] = scene.kiln.sharpness_range;
      this.logSharpness = [Math.log(low), Math.log(high) - Math.log(low)];
      this.programs = {};
      const textured = scene.kiln.format === TEXTURED;
      if (textured) {
        this.programs.textured = this._texturedProgram(scene.kiln);
        this.featureScale = scene.kiln.feature_scale;
      }
      this.primitives = scene.primitives.map((p) => {
        const key = textured ? "textured" : p.lobes;
        if (!this.programs[key]) this.programs[key] = compile(gl, S.sceneVertex(p.lobes), S.sceneFragment(p.lobes));
        const vao = gl.createVertexArray();
        gl.bindVertexArray(vao);
        for (const [name, a] of Object.entries(p.attributes)) {
          const location = S.LOCATIONS[name];
          if (location === undefined) continue;
          gl.bindBuffer(gl.ARRAY_BUFFER, buffers[a.view]);
          gl.enableVertexAttribArray(location);
          gl.vertexAttribPointer(location, a.size, a.componentType, a.normalized, a.byteStride, a.byteOffset);
        }
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, buffers[p.indices.view]);
        gl.bindVertexArray(null);
        return { vao, program: key, count: p.indices.count, type: p.indices.componentType, offset: p.indices.byteOffset };
      });
      this.faces = scene.primitives.reduce((n, p) => n + p.indices.count / 3, 0);
      this.gpuBytes = { buffers: bufferBytes, textures: textured ? this.textures.bytes : 0 };
      this.gpuBytes.total = this.gpuBytes.buffers + this.gpuBytes.textures;
      this.model = textured
        ? `model B: triplanes 3×${scene.kiln.planes.resolution}² + voxels ${scene.kiln.voxels.resolution}³`
        : `model A: per-vertex SG`;
      this.plainProgram = compile(gl, S.PLAIN_VERTEX, S.PLAIN_FRAGMENT);
      this.copyProgram = compile(gl, S.FULLSCREEN_VERTEX, S.COPY_FRAGMENT);
      this.resolveProgram = compile(gl, S.FULLSCREEN_VERTEX, S.RESOLVE_FRAGMENT);
      this.emptyVao = gl.createVertexArray();
    }

    // Model B's program, its samplers pointed at the units textures.bindTextures uses.
    _texturedProgram(kiln) {
      const gl = this.gl;
      const program = compile(gl, S.TEXTURED_VERTEX, S.texturedFragment(kiln));
      gl.useProgram(program.handle);
      S.texturedSamplers(kiln).forEach((name, unit) => gl.uniform1i(program.uniforms[name], unit));
      gl.useProgram(null);
      return program;
    }

    _namedCamera(value) {
      if (typeof value === "object") return value;
      const text = String(value).trim();
      if (text.startsWith("{")) return JSON.parse(text);
      const byName = this.scene.cameras.findIndex((c) => c.name === text);
      if (byName >= 0) return byName;
      const index = Number(text);
      if (Number.isInteger(index) && index >= 0 && index < this.scene.cameras.length) return index;
      throw new Error(`no camera ${JSON.stringify(text)}: the scene has ${this.scene.cameras.length} (give an index, a name or a JSON camera)`);
    }

    // A training camera by index, or a camera object. Keeps the TAA history (it reprojects).
    setCamera(camera) {
      if (typeof camera === "number") {
        const count = this.scene.cameras.length;
        if (!count) throw new Error("the scene has no cameras");
        this.cameraIndex = ((camera % count) + count) % count;
        camera = this.scene.cameras[this.cameraIndex];
      }
      for (const key of ["fx", "fy", "cx", "cy", "width", "height", "c2w"]) {
        if (camera[key] === undefined) throw new Error(`a camera needs ${key}`);
      }
      this.cameraName = camera.name || "";
      this.controls.setCamera(camera);
    }

    setOptions(changes) {
      Object.assign(this.options, changes);
      this.resetHistory();
    }

    resetHistory() {
      if (this.targets) this.targets.valid = false;
      this.previousClip = null;
    }

    _targets() {
      const width = this.canvas.width;
      const height = this.canvas.height;
      if (!this.targets || this.targets.width !== width || this.targets.height !== height) {
        if (this.targets) this.targets.dispose();
        this.targets = new Kiln.taa.FrameTargets(this.gl, width, height);
        this.previousClip = null;
      }
      return this.targets;
    }

    _depthRange(eye, forward) {
      const { min, max } = this.scene.kiln.bounds;
      let far = 0;
      for (let k = 0; k < 8; k++) {
        const corner = [k & 1 ? max[0] : min[0], k & 2 ? max[1] : min[1], k & 4 ? max[2] : min[2]];
        far = Math.max(far, M.dot(M.sub(corner, eye), forward));
      }
      far = Math.max(far * 1.01, 1e-3);
      return [far * 1e-4, far];
    }

    // Draws one frame into the canvas.
    frame() {
      const gl = this.gl;
      const started = performance.now();
      this._resizeCanvas();
      const targets = this._targets();
      const { width, height } = targets;
      const c2w = this.controls.c2w();
      const eye = M.column(c2w, 3);
      const [near, far] = this._depthRange(eye, M.column(c2w, 2));
      const intrinsics = this.controls.intrinsics(width, height);
      const taa = this.options.aa === "taa";
      const jitter = taa ? Kiln.taa.jitter(this.frameIndex) : [0, 0];
      const view = M.viewMatrix(c2w);
      const clip = M.multiply(M.projectionMatrix(intrinsics, width, height, near, far, null), view);
      const jittered = M.multiply(M.projectionMatrix(intrinsics, width, height, near, far, jitter), view);

      gl.bindFramebuffer(gl.FRAMEBUFFER, targets.scene);
      gl.viewport(0, 0, width, height);
      gl.clearColor(this.clear[0], this.clear[1], this.clear[2], 1);
      gl.clearDepth(1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      gl.depthFunc(gl.LESS);
      gl.disable(gl.CULL_FACE);
      const clipF32 = new Float32Array(jittered);
      const plain = this.options.shader === "plain";
      if (this.textures && !plain) Kiln.textures.bindTextures(gl, this.textures);
      for (const p of this.primitives) {
        const program = plain ? this.plainProgram : this.programs[p.program];
        gl.useProgram(program.handle);
        gl.uniformMatrix4fv(program.uniforms.clipFromWorld, false, clipF32);
        if (!plain) {
          gl.uniform3f(program.uniforms.eye, eye[0], eye[1], eye[2]);
          gl.uniform1i(program.uniforms.mode, S.MODES[this.options.mode]);
          gl.uniform1f(program.uniforms.logSharpnessMin, this.logSharpness[0]);
          gl.uniform1f(program.uniforms.logSharpnessRange, this.logSharpness[1]);
          if (p.program === "textured") gl.uniform1f(program.uniforms.featureScale, this.featureScale);
        }
        gl.bindVertexArray(p.vao);
        gl.drawElements(gl.TRIANGLES, p.count, p.type, p.offset);
      }
      gl.bindVertexArray(this.emptyVao);
      let shown = targets.colour;
      if (taa) {
        const reproject = this.previousClip ? M.multiply(this.previousClip, M.invert(jittered)) : null;
        shown = Kiln.taa.resolve(gl, this.resolveProgram, targets, reproject, [(-2 * jitter[0]) / width, (2 * jitter[1]) / height]);
        this.previousClip = clip;
      } else {
        targets.valid = false;
      }
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      gl.viewport(0, 0, width, height);
      gl.disable(gl.DEPTH_TEST);
      gl.useProgram(this.copyProgram.handle);
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D, shown);
      gl.uniform1i(this.copyProgram.uniforms.source, 0);
      gl.drawArrays(gl.TRIANGLES, 0, 3);
      gl.bindVertexArray(null);
      this.frameIndex++;
      this.cpuMs = performance.now() - started;
    }

    _resizeCanvas() {
      const ratio = window.devicePixelRatio || 1;
      const width = Math.max(1, Math.round(this.canvas.clientWidth * ratio));
      const height = Math.max(1, Math.round(this.canvas.clientHeight * ratio));
      if (this.canvas.width !== width || this.canvas.height !== height) {
        this.canvas.width = width;
        this.canvas.height = height;
      }
    }

    // Scripted use (tests, `kiln bench viewer`): n frames, each finished on the GPU.
    renderFrames(count) {
      for (let i = 0; i < count; i++) this.frame();
      this.gl.finish();
    }

    // Milliseconds per frame, each frame drawn and finished (gl.finish) before the next.
    measure(count) {
      const times = [];
      for (let i = 0; i < count; i++) {
        const t0 = performance.now();
        this.frame();
        const pixel = new Uint8Array(4);
        this.gl.readPixels(0, 0, 1, 1, this.gl.RGBA, this.gl.UNSIGNED_BYTE, pixel); // waits for the GPU
        times.push(performance.now() - t0);
      }
      return times;
    }

    // The frame just drawn as base64 RGB bytes, rows from the top (call right after frame()).
    readPixels() {
      const gl = this.gl;
      const { width, height } = this.canvas;
      const rgba = new Uint8Array(width * height * 4);
      gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, rgba);
      const rgb = new Uint8Array(width * height * 3);
      for (let y = 0; y < height; y++) {
        const src = (height - 1 - y) * width * 4;
        const dst = y * width * 3;
        for (let x = 0; x < width; x++) {
          rgb[dst + 3 * x] = rgba[src + 4 * x];
          rgb[dst + 3 * x + 1] = rgba[src + 4 * x + 1];
          rgb[dst + 3 * x + 2] = rgba[src + 4 * x + 2];
        }
      }
      let binary = "";
      for (let i = 0; i < rgb.length; i += 0x8000) binary += String.fromCharCode.apply(null, rgb.subarray(i, i + 0x8000));
      return { width, height, data: btoa(binary) };
    }

    _loop() {
      let last = performance.now();
      const tick = (now) => {
        const seconds = Math.min((now - last) / 1000, 0.1);
        this.frameMs = this.frameMs ? 0.9 * this.frameMs + 0.1 * (now - last) : now - last;
        last = now;
        this.controls.update(seconds);
        this.frame();
        this._hud();
        requestAnimationFrame(tick);
      };
      requestAnimationFrame(tick);
    }

    _hud() {
      const hud = document.getElementById("hud");
      if (!hud || !this.options.hud) return;
      const camera = this.controls.fixed ? ` · camera ${this.cameraName || this.cameraIndex}` : "";
      hud.textContent =
        `${this.frameMs.toFixed(1)} ms/frame (${(1000 / Math.max(this.frameMs, 1e-3)).toFixed(0)} fps) · ` +
        `draw ${this.cpuMs.toFixed(1)} ms · ${this.model} · ${Math.round(this.faces).toLocaleString()} faces · ` +
        `${(this.gpuBytes.total / 1e6).toFixed(1)} MB on the GPU · ` +
        `${this.canvas.width}×${this.canvas.height} · ${this.options.mode} · ` +
        `${this.options.aa === "taa" ? "TAA" : "no AA"} · ${this.controls.fly ? "fly" : "orbit"}${camera}`;
    }

    _say(text, isError) {
      const message = document.getElementById("message");
      if (!message) return;
      message.textContent = text;
      message.className = isError ? "error" : "";
      message.style.display = text ? "block" : "none";
    }

    // Keys that change the viewer rather than move the camera.
    handleKey(key) {
      if (!this.loaded) return;
      const modes = Object.keys(S.MODES);
      if (key >= "1" && key <= String(modes.length)) this.setOptions({ mode: modes[Number(key) - 1] });
      else if (key === "t") this.setOptions({ aa: this.options.aa === "taa" ? "off" : "taa" });
      else if (key === "f") this.controls.fly = !this.controls.fly;
      else if (key === "]" && this.scene.cameras.length) this.setCamera((this.cameraIndex ?? -1) + 1);
      else if (key === "[" && this.scene.cameras.length) this.setCamera((this.cameraIndex ?? 1) - 1);
      else if (key === "h") document.getElementById("help").classList.toggle("shown");
    }
  }

  Kiln.Viewer = Viewer;
  Kiln.parseOptions = parseOptions;
})((window.Kiln = window.Kiln || {}));
