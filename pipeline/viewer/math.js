// Kiln viewer: 4x4 matrices (column-major Float64Array, as WebGL takes them) and the camera
// model of pipeline/cameras.py. Cameras are OpenCV pinholes: +x right, +y down, +z forward;
// c2w is camera-to-world [R | t] as 3 rows of 4; pixel (i, j)'s centre is (i + 0.5, j + 0.5).
(function (Kiln) {
  "use strict";

  function identity() {
    const m = new Float64Array(16);
    m[0] = m[5] = m[10] = m[15] = 1;
    return m;
  }

  function multiply(a, b) {
    const out = new Float64Array(16);
    for (let col = 0; col < 4; col++) {
      for (let row = 0; row < 4; row++) {
        let sum = 0;
        for (let k = 0; k < 4; k++) sum += a[k * 4 + row] * b[col * 4 + k];
        out[col * 4 + row] = sum;
      }
    }
    return out;
  }

  // The inverse by cofactors; throws for a singular matrix.
  function invert(m) {
    const inv = new Float64Array(16);
    inv[0] = m[5] * m[10] * m[15] - m[5] * m[11] * m[14] - m[9] * m[6] * m[15] + m[9] * m[7] * m[14] + m[13] * m[6] * m[11] - m[13] * m[7] * m[10];
    inv[4] = -m[4] * m[10] * m[15] + m[4] * m[11] * m[14] + m[8] * m[6] * m[15] - m[8] * m[7] * m[14] - m[12] * m[6] * m[11] + m[12] * m[7] * m[10];
    inv[8] = m[4] * m[9] * m[15] - m[4] * m[11] * m[13] - m[8] * m[5] * m[15] + m[8] * m[7] * m[13] + m[12] * m[5] * m[11] - m[12] * m[7] * m[9];
    inv[12] = -m[4] * m[9] * m[14] + m[4] * m[10] * m[13] + m[8] * m[5] * m[14] - m[8] * m[6] * m[13] - m[12] * m[5] * m[10] + m[12] * m[6] * m[9];
    inv[1] = -m[1] * m[10] * m[15] + m[1] * m[11] * m[14] + m[9] * m[2] * m[15] - m[9] * m[3] * m[14] - m[13] * m[2] * m[11] + m[13] * m[3] * m[10];
    inv[5] = m[0] * m[10] * m[15] - m[0] * m[11] * m[14] - m[8] * m[2] * m[15] + m[8] * m[3] * m[14] + m[12] * m[2] * m[11] - m[12] * m[3] * m[10];
    inv[9] = -m[0] * m[9] * m[15] + m[0] * m[11] * m[13] + m[8] * m[1] * m[15] - m[8] * m[3] * m[13] - m[12] * m[1] * m[11] + m[12] * m[3] * m[9];
    inv[13] = m[0] * m[9] * m[14] - m[0] * m[10] * m[13] - m[8] * m[1] * m[14] + m[8] * m[2] * m[13] + m[12] * m[1] * m[10] - m[12] * m[2] * m[9];
    inv[2] = m[1] * m[6] * m[15] - m[1] * m[7] * m[14] - m[5] * m[2] * m[15] + m[5] * m[3] * m[14] + m[13] * m[2] * m[7] - m[13] * m[3] * m[6];
    inv[6] = -m[0] * m[6] * m[15] + m[0] * m[7] * m[14] + m[4] * m[2] * m[15] - m[4] * m[3] * m[14] - m[12] * m[2] * m[7] + m[12] * m[3] * m[6];
    inv[10] = m[0] * m[5] * m[15] - m[0] * m[7] * m[13] - m[4] * m[1] * m[15] + m[4] * m[3] * m[13] + m[12] * m[1] * m[7] - m[12] * m[3] * m[5];
    inv[14] = -m[0] * m[5] * m[14] + m[0] * m[6] * m[13] + m[4] * m[1] * m[14] - m[4] * m[2] * m[13] - m[12] * m[1] * m[6] + m[12] * m[2] * m[5];
    inv[3] = -m[1] * m[6] * m[11] + m[1] * m[7] * m[10] + m[5] * m[2] * m[11] - m[5] * m[3] * m[10] - m[9] * m[2] * m[7] + m[9] * m[3] * m[6];
    inv[7] = m[0] * m[6] * m[11] - m[0] * m[7] * m[10] - m[4] * m[2] * m[11] + m[4] * m[3] * m[10] + m[8] * m[2] * m[7] - m[8] * m[3] * m[6];
    inv[11] = -m[0] * m[5] * m[11] + m[0] * m[7] * m[9] + m[4] * m[1] * m[11] - m[4] * m[3] * m[9] - m[8] * m[1] * m[7] + m[8] * m[3] * m[5];
    inv[15] = m[0] * m[5] * m[10] - m[0] * m[6] * m[9] - m[4] * m[1] * m[10] + m[4] * m[2] * m[9] + m[8] * m[1] * m[6] - m[8] * m[2] * m[5];
    const det = m[0] * inv[0] + m[1] * inv[4] + m[2] * inv[8] + m[3] * inv[12];
    if (det === 0) throw new Error("singular matrix");
    for (let i = 0; i < 16; i++) inv[i] /= det;
    return inv;
  }

  // World-to-camera (OpenCV) as a 4x4: [R^T | -R^T t].
  function viewMatrix(c2w) {
    const m = identity();
    const t = [c2w[0][3], c2w[1][3], c2w[2][3]];
    for (let row = 0; row < 3; row++) {
      let shift = 0;
      for (let col = 0; col < 3; col++) {
        m[col * 4 + row] = c2w[col][row]; // R^T
        shift -= c2w[col][row] * t[col];
      }
      m[12 + row] = shift;
    }
    return m;
  }

  // Clip coordinates from OpenCV camera coordinates for a W x H image. A pixel centre then
  // shows the image position (centre + jitter), jitter in pixels (right, down): the principal
  // point moves by -jitter. Depth maps [near, far] along +z to NDC [-1, 1].
  function projectionMatrix(intrinsics, width, height, near, far, jitter) {
    const [fx, fy, cx0, cy0] = intrinsics;
    const cx = cx0 - (jitter ? jitter[0] : 0);
    const cy = cy0 - (jitter ? jitter[1] : 0);
    const m = new Float64Array(16);
    m[0] = (2 * fx) / width;
    m[8] = (2 * cx) / width - 1;
    m[5] = (-2 * fy) / height;
    m[9] = 1 - (2 * cy) / height;
    m[10] = (far + near) / (far - near);
    m[14] = (-2 * far * near) / (far - near);
    m[11] = 1;
    return m;
  }

  // The camera's intrinsics for a canvas of another size: the image scaled to the canvas
  // height and centred, so the aspect ratio of what it sees is kept.
  function fitIntrinsics(camera, width, height) {
    const s = height / camera.height;
    return [camera.fx * s, camera.fy * s, camera.cx * s + (width - camera.width * s) / 2, camera.cy * s];
  }

  const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  const length = (a) => Math.sqrt(dot(a, a));
  const normalize = (a) => scale(a, 1 / Math.max(length(a), 1e-12));

  // c2w (3 rows of 4) of a camera at `eye` looking along unit `forward`, `up` roughly up.
  function lookAlong(eye, forward, up) {
    const z = normalize(forward);
    const x = normalize(cross(z, up));
    const y = cross(z, x);
    return [0, 1, 2].map((r) => [x[r], y[r], z[r], eye[r]]);
  }

  function column(c2w, k) {
    return [c2w[0][k], c2w[1][k], c2w[2][k]];
  }

  Kiln.math = {
    identity, multiply, invert, viewMatrix, projectionMatrix, fitIntrinsics, lookAlong, column,
    add, sub, scale, dot, cross, length, normalize,
  };
})((window.Kiln = window.Kiln || {}));
