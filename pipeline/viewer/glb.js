// Kiln viewer: fetching and reading the exported scene (pipeline/gltf_export.py's layouts:
// "bakedsdf-sg", model A, per-vertex spherical Gaussians, and "bog-triplane-sg", model B,
// triplane + voxel textures, whose images textures.js decodes).
// A file served gzipped with Content-Encoding arrives decoded; a .glb.gz served as plain bytes
// (object storage, a file server) is recognised by its gzip magic and decoded here.
(function (Kiln) {
  "use strict";

  const GLB_MAGIC = 0x46546c67; // "glTF"
  const CHUNK_JSON = 0x4e4f534a;
  const CHUNK_BIN = 0x004e4942;
  const WIDTHS = { SCALAR: 1, VEC2: 2, VEC3: 3, VEC4: 4 };
  const FORMATS = ["bakedsdf-sg", "bog-triplane-sg"];

  async function fetchBytes(url, onProgress) {
    let response;
    try {
      response = await fetch(url);
    } catch (error) {
      throw new Error(`could not fetch ${url}: ${error.message}`);
    }
    if (!response.ok) throw new Error(`could not fetch ${url}: HTTP ${response.status}${await reason(response)}`);
    const total = Number(response.headers.get("Content-Length")) || 0;
    const reader = response.body.getReader();
    const chunks = [];
    let received = 0;
    for (;;) {
      const { done, value } = await reader.read();
      if (done) break;
      chunks.push(value);
      received += value.length;
      if (onProgress) onProgress(received, total);
    }
    const bytes = new Uint8Array(received);
    let offset = 0;
    for (const chunk of chunks) {
      bytes.set(chunk, offset);
      offset += chunk.length;
    }
    return bytes;
  }

  // What an error response says, where it says it plainly (the API's JSON `detail`, short
  // plain text); an HTML error page is left out.
  async function reason(response) {
    const type = response.headers.get("Content-Type") || "";
    try {
      if (type.includes("json")) {
        const body = await response.json();
        return body.detail ? `: ${typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)}` : "";
      }
      if (type.startsWith("text/plain")) {
        const text = (await response.text()).trim();
        return text && text.length <= 300 ? `: ${text}` : "";
      }
    } catch (error) {
      return "";
    }
    return "";
  }

  async function gunzip(bytes) {
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
    return new Uint8Array(await new Response(stream).arrayBuffer());
  }

  // {json, bin}: the JSON chunk parsed, the BIN chunk as a Uint8Array.
  function parseGlb(bytes) {
    if (bytes.length < 20) throw new Error("not a GLB: too short");
    const data = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    if (data.getUint32(0, true) !== GLB_MAGIC) throw new Error("not a GLB: bad magic");
    if (data.getUint32(4, true) !== 2) throw new Error("not a glTF 2.0 GLB");
    let json = null;
    let bin = null;
    for (let offset = 12; offset + 8 <= bytes.length; ) {
      const length = data.getUint32(offset, true);
      const type = data.getUint32(offset + 4, true);
      const body = bytes.subarray(offset + 8, offset + 8 + length);
      if (type === CHUNK_JSON) json = JSON.parse(new TextDecoder().decode(body));
      else if (type === CHUNK_BIN) bin = body;
      offset += 8 + length;
    }
    if (!json) throw new Error("GLB has no JSON chunk");
    return { json, bin: bin || new Uint8Array(0) };
  }

  function accessor(json, index) {
    const a = json.accessors[index];
    const view = json.bufferViews[a.bufferView];
    return {
      view: a.bufferView,
      componentType: a.componentType,
      size: WIDTHS[a.type],
      normalized: !!a.normalized,
      count: a.count,
      byteOffset: a.byteOffset || 0,
      byteStride: view.byteStride || 0,
      min: a.min,
      max: a.max,
    };
  }

  // The scene: primitives with their accessors, the bufferViews' bytes and targets, the
  // textures' images ({name, mimeType, bytes}, by texture index), Kiln's facts (`kiln`: format,
  // decodings, sharpness range, clear colour, bounds; model B's texture manifest) and cameras.
  function readScene(bytes) {
    const { json, bin } = parseGlb(bytes);
    const extras = (json.asset && json.asset.extras) || {};
    const kiln = extras.kiln;
    if (!kiln) throw new Error("this glTF was not written by Kiln (no asset.extras.kiln)");
    if (!FORMATS.includes(kiln.format)) {
      throw new Error(`scene format ${JSON.stringify(kiln.format)} is not one this viewer draws (${FORMATS.join(", ")})`);
    }
    const views = json.bufferViews.map((view) => ({
      bytes: bin.subarray(view.byteOffset || 0, (view.byteOffset || 0) + view.byteLength),
      target: view.target,
    }));
    const primitives = json.meshes[0].primitives.map((p) => {
      const attributes = {};
      for (const [name, index] of Object.entries(p.attributes)) attributes[name] = accessor(json, index);
      let lobes = 0;
      while (`_sg_mean_${lobes}` in attributes) lobes++;
      return { lobes, attributes, indices: accessor(json, p.indices), mode: p.mode === undefined ? 4 : p.mode };
    });
    const textures = (json.textures || []).map((texture) => {
      const image = json.images[texture.source];
      if (image.bufferView === undefined) throw new Error(`image ${texture.source} is not in the GLB's buffer`);
      return { name: image.name || texture.name || "", mimeType: image.mimeType, bytes: views[image.bufferView].bytes };
    });
    return { kiln, extras, views, primitives, textures, cameras: extras.cameras || [] };
  }

  async function loadScene(url, onProgress) {
    let bytes = await fetchBytes(url, onProgress);
    if (bytes[0] === 0x1f && bytes[1] === 0x8b) bytes = await gunzip(bytes);
    return readScene(bytes);
  }

  Kiln.glb = { loadScene, readScene, parseGlb };
})((window.Kiln = window.Kiln || {}));
