// Kiln viewer: the camera and its controls. Orbit (drag turns the camera about a target) and
// fly (drag turns it in place, WASD / QE move it), mouse, touch (one finger turns, two pinch
// and pan) and keyboard. A camera given as a whole (a training camera, ?camera=...) is used
// exactly, intrinsics and roll included, until the user moves; from then on it is an orbit
// about a target in front of it, with "up" the scene's up (the mean of the cameras' up axes).
(function (Kiln) {
  "use strict";
  const M = Kiln.math;
  const MAX_PITCH = (89 * Math.PI) / 180;

  class CameraControls {
    constructor(element, { up, centre, radius }) {
      this.element = element;
      this.up = M.normalize(up);
      const helper = Math.abs(this.up[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
      this.e1 = M.normalize(M.cross(this.up, helper));
      this.e2 = M.cross(this.up, this.e1);
      this.centre = centre;
      this.radius = radius;
      this.fly = false;
      this.fovY = (50 * Math.PI) / 180;
      this.target = centre.slice();
      this.distance = 2.5 * radius;
      this.yaw = 0.6;
      this.pitch = 0.4;
      this.fixed = null; // a whole camera, used as is until the user moves
      this.keys = new Set();
      this.pointers = new Map();
      this.changed = true;
      this._listen();
    }

    // Use `camera` (fx, fy, cx, cy, width, height, c2w) exactly.
    setCamera(camera) {
      this.fixed = camera;
      const forward = M.column(camera.c2w, 2);
      const eye = M.column(camera.c2w, 3);
      const away = M.scale(forward, -1);
      this.pitch = Math.asin(Math.max(-1, Math.min(1, M.dot(away, this.up))));
      this.yaw = Math.atan2(M.dot(away, this.e2), M.dot(away, this.e1));
      this.distance = Math.max(M.dot(M.sub(this.centre, eye), forward), 0.1 * this.radius);
      this.target = M.add(eye, M.scale(forward, this.distance));
      this.fovY = 2 * Math.atan(camera.height / 2 / camera.fy);
      this.changed = true;
    }

    _away() {
      const c = Math.cos(this.pitch);
      return M.add(M.add(M.scale(this.e1, c * Math.cos(this.yaw)), M.scale(this.e2, c * Math.sin(this.yaw))), M.scale(this.up, Math.sin(this.pitch)));
    }

    eye() {
      return this.fixed ? M.column(this.fixed.c2w, 3) : M.add(this.target, M.scale(this._away(), this.distance));
    }

    c2w() {
      if (this.fixed) return this.fixed.c2w;
      return M.lookAlong(this.eye(), M.scale(this._away(), -1), this.up);
    }

    intrinsics(width, height) {
      if (this.fixed) return M.fitIntrinsics(this.fixed, width, height);
      const f = height / 2 / Math.tan(this.fovY / 2);
      return [f, f, width / 2, height / 2];
    }

    // Per frame: keyboard movement over `seconds`; true when the camera moved.
    update(seconds) {
      const speed = this.radius * (this.keys.has("Shift") ? 2.0 : 0.5) * seconds;
      const turn = 1.2 * seconds;
      const away = this._away();
      const forward = M.scale(away, -1);
      const right = M.normalize(M.cross(forward, this.up));
      let move = [0, 0, 0];
      const step = (dir, s) => (move = M.add(move, M.scale(dir, s)));
      if (this.keys.has("w")) step(forward, speed);
      if (this.keys.has("s")) step(forward, -speed);
      if (this.keys.has("d")) step(right, speed);
      if (this.keys.has("a")) step(right, -speed);
      if (this.keys.has("e")) step(this.up, speed);
      if (this.keys.has("q")) step(this.up, -speed);
      let moved = M.length(move) > 0;
      if (moved) {
        this._release();
        this.target = M.add(this.target, move);
      }
      const yaw = (this.keys.has("ArrowLeft") ? 1 : 0) - (this.keys.has("ArrowRight") ? 1 : 0);
      const pitch = (this.keys.has("ArrowUp") ? 1 : 0) - (this.keys.has("ArrowDown") ? 1 : 0);
      if (yaw || pitch) {
        this.rotate(yaw * turn, pitch * turn);
        moved = true;
      }
      if (moved) this.changed = true;
      const changed = this.changed;
      this.changed = false;
      return changed;
    }

    // Turns by (yaw, pitch) radians: about the target (orbit) or in place (fly).
    rotate(yaw, pitch) {
      this._release();
      const eye = this.eye();
      this.yaw += yaw;
      this.pitch = Math.max(-MAX_PITCH, Math.min(MAX_PITCH, this.pitch + pitch));
      if (this.fly) this.target = M.sub(eye, M.scale(this._away(), this.distance));
      this.changed = true;
    }

    dolly(factor) {
      this._release();
      if (this.fly) {
        const forward = M.scale(this._away(), -1);
        this.target = M.add(this.target, M.scale(forward, (1 - factor) * this.distance));
      } else {
        this.distance = Math.max(this.distance * factor, 1e-3 * this.radius);
      }
      this.changed = true;
    }

    // Moves camera and target by (dx, dy) pixels of the canvas.
    pan(dx, dy) {
      this._release();
      const away = this._away();
      const right = M.normalize(M.cross(M.scale(away, -1), this.up));
      const screenUp = M.cross(right, M.scale(away, -1));
      const perPixel = (2 * this.distance * Math.tan(this.fovY / 2)) / Math.max(this.element.clientHeight, 1);
      this.target = M.add(this.target, M.add(M.scale(right, -dx * perPixel), M.scale(screenUp, dy * perPixel)));
      this.changed = true;
    }

    _release() {
      this.fixed = null;
    }

    _listen() {
      const el = this.element;
      el.style.touchAction = "none";
      el.addEventListener("contextmenu", (e) => e.preventDefault());
      el.addEventListener("pointerdown", (e) => {
        el.setPointerCapture(e.pointerId);
        this.pointers.set(e.pointerId, { x: e.clientX, y: e.clientY, button: e.button, shift: e.shiftKey });
      });
      const end = (e) => this.pointers.delete(e.pointerId);
      el.addEventListener("pointerup", end);
      el.addEventListener("pointercancel", end);
      el.addEventListener("pointermove", (e) => {
        const p = this.pointers.get(e.pointerId);
        if (!p) return;
        const dx = e.clientX - p.x;
        const dy = e.clientY - p.y;
        if (this.pointers.size === 1) {
          if (p.button === 2 || p.button === 1 || p.shift) this.pan(dx, dy);
          else this.rotate(-dx * 0.005, dy * 0.005);
        } else if (this.pointers.size === 2) {
          const [a, b] = [...this.pointers.values()];
          const before = Math.hypot(a.x - b.x, a.y - b.y);
          p.x = e.clientX;
          p.y = e.clientY;
          const after = Math.hypot(a.x - b.x, a.y - b.y);
          if (before > 0 && after > 0) this.dolly(before / after);
          this.pan(dx / 2, dy / 2);
          return;
        }
        p.x = e.clientX;
        p.y = e.clientY;
      });
      el.addEventListener(
        "wheel",
        (e) => {
          e.preventDefault();
          this.dolly(Math.exp(e.deltaY * 0.001));
        },
        { passive: false },
      );
      window.addEventListener("keydown", (e) => {
        if (e.target instanceof HTMLInputElement || e.target instanceof HTMLSelectElement) return;
        this.keys.add(e.key.length === 1 ? e.key.toLowerCase() : e.key);
      });
      window.addEventListener("keyup", (e) => this.keys.delete(e.key.length === 1 ? e.key.toLowerCase() : e.key));
      window.addEventListener("blur", () => this.keys.clear());
    }
  }

  // The scene's up: the mean up axis (-y in OpenCV) of the cameras, else +z.
  function sceneUp(cameras) {
    let sum = [0, 0, 0];
    for (const camera of cameras) sum = M.sub(sum, M.column(camera.c2w, 1));
    return M.length(sum) > 1e-6 ? M.normalize(sum) : [0, 0, 1];
  }

  Kiln.CameraControls = CameraControls;
  Kiln.sceneUp = sceneUp;
})((window.Kiln = window.Kiln || {}));
