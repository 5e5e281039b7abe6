// Kiln viewer: temporal anti-aliasing. Each frame the scene is drawn with the projection
// shifted by a sub-pixel jitter (a 4 x 4 grid of offsets, the reference renderer's 16 sub-rays,
// visited in a well-spread order), into a colour and a float depth texture. The resolve pass
// finds, per pixel, where its surface was in the previous frame (depth, the inverse of this
// frame's jittered projection and the previous frame's unjittered one), reads the history
// there and blends: while the camera is still the history is exact and every jittered sample
// is averaged equally (16 frames give the 16-sample supersampled image); while it moves the
// history is read with a Catmull-Rom filter, clipped to the variance box of this frame's 3 x 3
// neighbourhood, and remembered for fewer frames. History is RGBA16F (count in alpha).
(function (Kiln) {
  "use strict";
  // The 4 x 4 grid cells in an order in which every prefix is spread over the pixel.
  const ORDER = [
    [0, 0], [2, 2], [2, 0], [0, 2], [1, 1], [3, 3], [3, 1], [1, 3],
    [1, 0], [3, 2], [3, 0], [1, 2], [0, 1], [2, 3], [2, 1], [0, 3],
  ];
  const STILL_SAMPLES = 16;
  const MOVING_SAMPLES = 8;

  // Jitter k (pixels, right and down from the pixel centre).
  function jitter(k) {
    const [a, b] = ORDER[k % ORDER.length];
    return [(a + 0.5) / 4 - 0.5, (b + 0.5) / 4 - 0.5];
  }

  function texture(gl, internal, format, type, width, height, filter) {
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.texStorage2D(gl.TEXTURE_2D, 1, internal, width, height);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, filter);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, filter);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    return t;
  }

  function framebuffer(gl, colour, depth) {
    const fb = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, colour, 0);
    if (depth) gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.TEXTURE_2D, depth, 0);
    const status = gl.checkFramebufferStatus(gl.FRAMEBUFFER);
    if (status !== gl.FRAMEBUFFER_COMPLETE) throw new Error(`framebuffer incomplete (0x${status.toString(16)})`);
    return fb;
  }

  // The scene target (colour + depth) and the two history buffers, for one canvas size.
  class FrameTargets {
    constructor(gl, width, height) {
      this.gl = gl;
      this.width = width;
      this.height = height;
      this.floatHistory = !!gl.getExtension("EXT_color_buffer_float");
      this.colour = texture(gl, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, width, height, gl.NEAREST);
      this.depth = texture(gl, gl.DEPTH_COMPONENT32F, gl.DEPTH_COMPONENT, gl.FLOAT, width, height, gl.NEAREST);
      this.scene = framebuffer(gl, this.colour, this.depth);
      const format = this.floatHistory ? gl.RGBA16F : gl.RGBA8;
      this.history = [0, 1].map(() => texture(gl, format, gl.RGBA, gl.FLOAT, width, height, gl.LINEAR));
      this.historyFb = this.history.map((t) => framebuffer(gl, t, null));
      this.latest = 0;
      this.valid = false;
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    }

    dispose() {
      const gl = this.gl;
      [this.colour, this.depth, ...this.history].forEach((t) => gl.deleteTexture(t));
      [this.scene, ...this.historyFb].forEach((f) => gl.deleteFramebuffer(f));
    }
  }

  // Resolve into the next history buffer; returns the texture that now holds the frame.
  function resolve(gl, program, targets, reproject, jitterNdc) {
    const next = 1 - targets.latest;
    gl.bindFramebuffer(gl.FRAMEBUFFER, targets.historyFb[next]);
    gl.viewport(0, 0, targets.width, targets.height);
    gl.disable(gl.DEPTH_TEST);
    gl.useProgram(program.handle);
    const u = program.uniforms;
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, targets.colour);
    gl.uniform1i(u.currentFrame, 0);
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, targets.depth);
    gl.uniform1i(u.depth, 1);
    gl.activeTexture(gl.TEXTURE2);
    gl.bindTexture(gl.TEXTURE_2D, targets.history[targets.latest]);
    gl.uniform1i(u.history, 2);
    gl.uniformMatrix4fv(u.reproject, false, new Float32Array(reproject || Kiln.math.identity()));
    gl.uniform2f(u.jitterNdc, jitterNdc[0], jitterNdc[1]);
    gl.uniform2f(u.size, targets.width, targets.height);
    gl.uniform1f(u.stillSamples, STILL_SAMPLES);
    gl.uniform1f(u.movingSamples, MOVING_SAMPLES);
    gl.uniform1i(u.historyValid, targets.valid && reproject ? 1 : 0);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    targets.latest = next;
    targets.valid = true;
    return targets.history[next];
  }

  Kiln.taa = { jitter, resolve, FrameTargets, STILL_SAMPLES, MOVING_SAMPLES };
})((window.Kiln = window.Kiln || {}));
