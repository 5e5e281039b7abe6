// Kiln viewer: model B's textures ("bog-triplane-sg", pipeline/gltf_export.py). Each PNG atlas
// is decoded here, byte for byte: its alpha is a channel, not opacity, and a browser's image
// decoder may premultiply or colour-manage it (createImageBitmap's options are not honoured
// everywhere), so the zlib stream goes through DecompressionStream and the rows are unfiltered
// in script. The atlases become one TEXTURE_2D_ARRAY per plane (layer g = RGBA group g) and one
// TEXTURE_3D per voxel group (slice k = z index k), RGBA8, one level, LINEAR and CLAMP_TO_EDGE:
// the GPU's bilinear and trilinear filtering are then pipeline/volume_textures.py's sampling,
// texel i centred at (i + 0.5) / N, trilinear across slices included.
(function (Kiln) {
  "use strict";

  const SIGNATURE = [137, 80, 78, 71, 13, 10, 26, 10];
  const CHANNELS = 4; // RGBA, 8 bits each

  // {width, height, pixels}: an 8-bit RGBA, non-interlaced PNG's pixels (Uint8Array, rows from
  // the image's top, 4 bytes a pixel), exactly as stored.
  async function decodePng(bytes) {
    if (bytes.length < 8 || SIGNATURE.some((b, i) => bytes[i] !== b)) throw new Error("image is not a PNG");
    const data = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    let header = null;
    const compressed = [];
    for (let offset = 8; offset + 12 <= bytes.length; ) {
      const length = data.getUint32(offset);
      const type = String.fromCharCode(...bytes.subarray(offset + 4, offset + 8));
      const body = bytes.subarray(offset + 8, offset + 8 + length);
      if (body.length !== length) throw new Error(`PNG chunk ${type} runs past the image`);
      if (type === "IHDR") {
        header = {
          width: data.getUint32(offset + 8),
          height: data.getUint32(offset + 12),
          depth: body[8],
          colour: body[9],
          compression: body[10],
          filter: body[11],
          interlace: body[12],
        };
      } else if (type === "IDAT") {
        compressed.push(body);
      } else if (type === "IEND") {
        break;
      }
      offset += 12 + length;
    }
    if (!header) throw new Error("PNG has no IHDR chunk");
    const { width, height, depth, colour, compression, filter, interlace } = header;
    if (depth !== 8 || colour !== 6 || compression !== 0 || filter !== 0 || interlace !== 0) {
      throw new Error(`PNG is not 8-bit RGBA without interlacing (bit depth ${depth}, colour type ${colour}, interlace ${interlace})`);
    }
    const stream = new Blob(compressed).stream().pipeThrough(new DecompressionStream("deflate"));
    const filtered = new Uint8Array(await new Response(stream).arrayBuffer());
    return { width, height, pixels: unfilter(filtered, width, height) };
  }

  // PNG's five scanline filters undone (the PNG specification, section 9), 4 bytes a pixel.
  function unfilter(filtered, width, height) {
    const stride = width * CHANNELS;
    if (filtered.length < height * (stride + 1)) throw new Error("PNG image data is shorter than its size");
    const out = new Uint8Array(height * stride);
    const zeros = new Uint8Array(stride);
    for (let y = 0; y < height; y++) {
      const start = y * (stride + 1);
      const type = filtered[start];
      const f = filtered.subarray(start + 1, start + 1 + stride);
      const row = out.subarray(y * stride, (y + 1) * stride);
      const up = y ? out.subarray((y - 1) * stride, y * stride) : zeros;
      const n = CHANNELS;
      if (type === 0) {
        row.set(f);
      } else if (type === 1) {
        for (let i = 0; i < n; i++) row[i] = f[i];
        for (let i = n; i < stride; i++) row[i] = f[i] + row[i - n];
      } else if (type === 2) {
        for (let i = 0; i < stride; i++) row[i] = f[i] + up[i];
      } else if (type === 3) {
        for (let i = 0; i < n; i++) row[i] = f[i] + (up[i] >> 1);
        for (let i = n; i < stride; i++) row[i] = f[i] + ((row[i - n] + up[i]) >> 1);
      } else if (type === 4) {
        for (let i = 0; i < n; i++) row[i] = f[i] + up[i]; // Paeth with a = c = 0 picks b
        for (let i = n; i < stride; i++) {
          const a = row[i - n];
          const b = up[i];
          const c = up[i - n];
          const pa = Math.abs(b - c);
          const pb = Math.abs(a - c);
          const pc = Math.abs(a + b - 2 * c);
          row[i] = f[i] + (pa <= pb && pa <= pc ? a : pb <= pc ? b : c);
        }
      } else {
        throw new Error(`PNG row ${y} has an unknown filter type ${type}`);
      }
    }
    return out;
  }

  // A texture of `target` (TEXTURE_2D_ARRAY or TEXTURE_3D) whose layer k is the atlas's tile k:
  // tile k sits at column k // rows, row k % rows. Each column of tiles is one upload (the pixel
  // store's row length is the atlas's width, its image height one tile).
  function atlasTexture(gl, target, image, atlas) {
    const { tile, tiles, rows, columns, width, height } = atlas;
    if (image.width !== width || image.height !== height) {
      throw new Error(`texture atlas is ${image.width} x ${image.height}, the manifest says ${width} x ${height}`);
    }
    if (rows * columns < tiles) throw new Error(`an atlas of ${rows} x ${columns} tiles cannot hold ${tiles}`);
    const texture = gl.createTexture();
    gl.bindTexture(target, texture);
    gl.texStorage3D(target, 1, gl.RGBA8, tile, tile, tiles);
    gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
    for (const wrap of [gl.TEXTURE_WRAP_S, gl.TEXTURE_WRAP_T, gl.TEXTURE_WRAP_R]) gl.texParameteri(target, wrap, gl.CLAMP_TO_EDGE);
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
    gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 4);
    gl.pixelStorei(gl.UNPACK_ROW_LENGTH, width);
    gl.pixelStorei(gl.UNPACK_IMAGE_HEIGHT, tile);
    for (let column = 0; column < columns && column * rows < tiles; column++) {
      const first = column * rows;
      gl.pixelStorei(gl.UNPACK_SKIP_PIXELS, column * tile);
      gl.texSubImage3D(target, 0, 0, 0, first, tile, tile, Math.min(rows, tiles - first), gl.RGBA, gl.UNSIGNED_BYTE, image.pixels);
    }
    for (const parameter of [gl.UNPACK_ROW_LENGTH, gl.UNPACK_IMAGE_HEIGHT, gl.UNPACK_SKIP_PIXELS]) gl.pixelStorei(parameter, 0);
    gl.bindTexture(target, null);
    return texture;
  }

  // The manifest's textures are ones this viewer and this GPU can hold.
  function checkTextures(gl, planes, voxels) {
    if (planes.atlas.tile !== planes.resolution || voxels.atlas.tile !== voxels.resolution || voxels.atlas.tiles !== voxels.resolution) {
      throw new Error("the manifest's atlases do not match its plane and voxel resolutions");
    }
    const limits = [
      [planes.resolution, gl.getParameter(gl.MAX_TEXTURE_SIZE), "triplane textures", "texels a side"],
      [planes.atlas.tiles, gl.getParameter(gl.MAX_ARRAY_TEXTURE_LAYERS), "texture arrays", "layers"],
      [voxels.resolution, gl.getParameter(gl.MAX_3D_TEXTURE_SIZE), "3D textures (the voxel grid)", "texels a side"],
    ];
    for (const [needed, most, what, unit] of limits) {
      if (needed > most) throw new Error(`this scene needs ${needed} ${unit} but this GPU's ${what} take at most ${most}`);
    }
  }

  // The scene's textures on the GPU: {planes: [3 TEXTURE_2D_ARRAY], voxels: [6 TEXTURE_3D],
  // bytes}, from the images named by the manifest (scene.kiln.planes / voxels .textures).
  async function loadTextures(gl, scene) {
    const { planes, voxels } = scene.kiln;
    checkTextures(gl, planes, voxels);
    const decode = (index) => {
      const texture = scene.textures[index];
      if (!texture) throw new Error(`the scene has no texture ${index}`);
      if (texture.mimeType !== "image/png") throw new Error(`texture ${index} is ${texture.mimeType}, not image/png`);
      return decodePng(texture.bytes);
    };
    const [planeImages, voxelImages] = await Promise.all([
      Promise.all(planes.textures.map(decode)),
      Promise.all(voxels.textures.map(decode)),
    ]);
    const result = {
      planes: planeImages.map((image) => atlasTexture(gl, gl.TEXTURE_2D_ARRAY, image, planes.atlas)),
      voxels: voxelImages.map((image) => atlasTexture(gl, gl.TEXTURE_3D, image, voxels.atlas)),
    };
    const texels = planes.textures.length * planes.atlas.tiles * planes.resolution ** 2 + voxels.textures.length * voxels.resolution ** 3;
    result.bytes = texels * CHANNELS;
    const error = gl.getError(); // once, at load: OUT_OF_MEMORY is what large grids run into
    if (error !== gl.NO_ERROR) {
      const what = error === gl.OUT_OF_MEMORY ? "out of GPU memory" : `GL error 0x${error.toString(16)}`;
      throw new Error(`uploading the textures (${(result.bytes / 1e6).toFixed(0)} MB) failed: ${what}`);
    }
    return result;
  }

  // Binds the textures to units 0 .. 8 in the order texturedFragment's samplers take them.
  function bindTextures(gl, textures) {
    textures.planes.forEach((t, k) => {
      gl.activeTexture(gl.TEXTURE0 + k);
      gl.bindTexture(gl.TEXTURE_2D_ARRAY, t);
    });
    textures.voxels.forEach((t, g) => {
      gl.activeTexture(gl.TEXTURE0 + textures.planes.length + g);
      gl.bindTexture(gl.TEXTURE_3D, t);
    });
    gl.activeTexture(gl.TEXTURE0);
  }

  Kiln.textures = { decodePng, atlasTexture, loadTextures, bindTextures };
})((window.Kiln = window.Kiln || {}));
