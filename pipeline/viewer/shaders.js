// Kiln viewer: GLSL ES 3.00 sources. The scene shader is pipeline/spherical_gaussians.py's
// `shade` per fragment: the interpolated 8-bit codes (u = byte / 255, as uint8 normalised
// attributes read) are decoded after interpolation, as the reference renderer does:
//   diffuse = u, sg colour = u, sg mean = normalize(2u - 1),
//   sharpness = exp(log(min) + u (log(max) - log(min))),
//   rgb = clamp(diffuse + sum_i colour_i exp(sharpness_i (mean_i . d - 1)), 0, 1)
// with d the unit direction from the camera to the fragment. LOBES is 3 on the near primitive
// and 1 on the far one. Model B's shader (texturedFragment) gets the same codes from textures:
// pipeline/volume_textures.py's shade_points per fragment, all lobes.
(function (Kiln) {
  "use strict";

  // Attribute locations, shared by every scene program.
  const LOCATIONS = { POSITION: 0, COLOR_0: 1 };
  for (let i = 0; i < 3; i++) {
    LOCATIONS[`_sg_mean_${i}`] = 2 + 3 * i;
    LOCATIONS[`_sg_color_${i}`] = 3 + 3 * i;
    LOCATIONS[`_sg_scale_${i}`] = 4 + 3 * i;
  }

  // Debug modes (uniform `mode`).
  const MODES = { full: 0, diffuse: 1, specular: 2, normals: 3 };

  function lobeDeclarations(lobes, qualifier) {
    let text = "";
    for (let i = 0; i < lobes; i++) {
      text += `${qualifier} vec3 vMean${i};\n${qualifier} vec3 vColor${i};\n${qualifier} float vScale${i};\n`;
    }
    return text;
  }

  function sceneVertex(lobes) {
    let inputs = "";
    let copies = "";
    for (let i = 0; i < lobes; i++) {
      inputs += `layout(location = ${2 + 3 * i}) in vec3 mean${i};\n`;
      inputs += `layout(location = ${3 + 3 * i}) in vec3 color${i};\n`;
      inputs += `layout(location = ${4 + 3 * i}) in float scale${i};\n`;
      copies += `  vMean${i} = mean${i};\n  vColor${i} = color${i};\n  vScale${i} = scale${i};\n`;
    }
    return `#version 300 es
layout(location = 0) in vec3 position;
layout(location = 1) in vec3 diffuse;
${inputs}
uniform mat4 clipFromWorld;
out vec3 vWorld;
out vec3 vDiffuse;
${lobeDeclarations(lobes, "out")}
void main() {
  vWorld = position;
  vDiffuse = diffuse;
${copies}  gl_Position = clipFromWorld * vec4(position, 1.0);
}
`;
  }

  // The spherical Gaussian of one lobe's codes along d, and the colour a debug mode shows of
  // the decoded diffuse and the lobes' sum: both scene shaders' common part.
  const LOBE = `vec3 lobe(vec3 meanCode, vec3 colourCode, float scaleCode, vec3 d) {
  vec3 mu = 2.0 * meanCode - 1.0;
  mu = mu / max(length(mu), 1e-6);
  float sharpness = exp(logSharpnessMin + scaleCode * logSharpnessRange);
  return colourCode * exp(sharpness * (dot(mu, d) - 1.0));
}
`;

  function finish(diffuse) {
    return `  vec3 rgb;
  if (mode == 1) {
    rgb = ${diffuse};
  } else if (mode == 2) {
    rgb = specular;
  } else if (mode == 3) {
    vec3 n = normalize(cross(dFdx(vWorld), dFdy(vWorld)));
    if (dot(n, d) > 0.0) n = -n;
    rgb = 0.5 + 0.5 * n;
  } else {
    rgb = ${diffuse} + specular;
  }
  colour = vec4(clamp(rgb, 0.0, 1.0), 1.0);
`;
  }

  function sceneFragment(lobes) {
    let lobeSum = "";
    for (let i = 0; i < lobes; i++) lobeSum += `  specular += lobe(vMean${i}, vColor${i}, vScale${i}, d);\n`;
    return `#version 300 es
precision highp float;
in vec3 vWorld;
in vec3 vDiffuse;
${lobeDeclarations(lobes, "in")}
uniform vec3 eye;
uniform int mode;
uniform float logSharpnessMin;
uniform float logSharpnessRange;
out vec4 colour;

${LOBE}
void main() {
  vec3 d = normalize(vWorld - eye);
  vec3 specular = vec3(0.0);
${lobeSum}${finish("vDiffuse")}}
`;
  }

  // Model B ("bog-triplane-sg"): only the position is interpolated. Per fragment x is contracted
  // (mip-NeRF 360: z = x |x|<=1, else (2 - 1/|x|) x/|x|, written as pipeline/contraction.py
  // writes it), texture coordinate s = (z + 2) / 4, and each RGBA group g sums its 4 samples
  // (the 3 planes' layer g, bilinear; voxel group g, trilinear), t in [0, 4]; the codes are
  // u = sigmoid(featureScale (2 t - 4)), channel c being group c / 4's component c % 4.
  const TEXTURED_VERTEX = `#version 300 es
layout(location = 0) in vec3 position;
uniform mat4 clipFromWorld;
out vec3 vWorld;
void main() {
  vWorld = position;
  gl_Position = clipFromWorld * vec4(position, 1.0);
}
`;

  // Sampler names, in the texture units textures.bindTextures binds them to.
  function texturedSamplers(kiln) {
    return [...kiln.planes.textures.map((_, k) => `plane${k}`), ...kiln.voxels.textures.map((_, g) => `voxels${g}`)];
  }

  // The fragment shader for the file's manifest (`asset.extras.kiln`): the planes' axes, the
  // channels' names and order and the lobe count come from it.
  function texturedFragment(kiln) {
    const groups = kiln.groups.length;
    if (kiln.planes.atlas.tiles !== groups || kiln.voxels.textures.length !== groups) {
      throw new Error(`the manifest's ${groups} channel groups do not match its textures`);
    }
    const swizzles = kiln.planes.axes.map(([a, b]) => "xyz"[a] + "xyz"[b]);
    const channel = (name) => {
      const c = kiln.channels.indexOf(name);
      if (c < 0) throw new Error(`the manifest has no channel ${name}`);
      return `u${Math.floor(c / 4)}.${"rgba"[c % 4]}`;
    };
    const vector = (prefix, components) => `vec3(${[...components].map((a) => channel(`${prefix}.${a}`)).join(", ")})`;
    let samples = "";
    for (let g = 0; g < groups; g++) {
      const taps = swizzles.map((axes, k) => `texture(plane${k}, vec3(s.${axes}, ${g}.0))`);
      samples += `  vec4 u${g} = code(${taps.join(" + ")} + texture(voxels${g}, s));\n`;
    }
    let lobeSum = "";
    for (let i = 0; i < kiln.lobes; i++) {
      lobeSum += `  specular += lobe(${vector(`sg_mean_${i}`, "xyz")}, ${vector(`sg_color_${i}`, "rgb")}, ${channel(`sg_scale_${i}`)}, d);\n`;
    }
    const samplers = texturedSamplers(kiln)
      .map((name) => `uniform ${name.startsWith("plane") ? "sampler2DArray" : "sampler3D"} ${name};`)
      .join("\n");
    return `#version 300 es
precision highp float;
precision highp sampler2DArray;
precision highp sampler3D;
in vec3 vWorld;
uniform vec3 eye;
uniform int mode;
uniform float logSharpnessMin;
uniform float logSharpnessRange;
uniform float featureScale;
${samplers}
out vec4 colour;

vec3 contract(vec3 x) {
  float magSq = max(1.0, dot(x, x));
  float mag = sqrt(magSq);
  return x * ((2.0 * mag - 1.0) / magSq);
}

vec4 code(vec4 t) {
  return 1.0 / (1.0 + exp(-featureScale * (2.0 * t - 4.0)));
}

${LOBE}
void main() {
  vec3 s = (contract(vWorld) + 2.0) / 4.0;
${samples}  vec3 d = normalize(vWorld - eye);
  vec3 specular = vec3(0.0);
${lobeSum}${finish(vector("diffuse", "rgb"))}}
`;
  }

  // What a generic glTF viewer draws of a Kiln scene: its diffuse vertex colour, nothing else
  // read or interpolated. The peer that `kiln bench viewer` measures the SG shader against.
  const PLAIN_VERTEX = `#version 300 es
layout(location = 0) in vec3 position;
layout(location = 1) in vec3 diffuse;
uniform mat4 clipFromWorld;
out vec3 vDiffuse;
void main() {
  vDiffuse = diffuse;
  gl_Position = clipFromWorld * vec4(position, 1.0);
}
`;
  const PLAIN_FRAGMENT = `#version 300 es
precision highp float;
in vec3 vDiffuse;
out vec4 colour;
void main() {
  colour = vec4(vDiffuse, 1.0);
}
`;

  // A triangle covering the screen; passes use gl_FragCoord.
  const FULLSCREEN_VERTEX = `#version 300 es
void main() {
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
`;

  const COPY_FRAGMENT = `#version 300 es
precision highp float;
uniform sampler2D source;
out vec4 colour;
void main() {
  colour = vec4(texelFetch(source, ivec2(gl_FragCoord.xy), 0).rgb, 1.0);
}
`;

  // Temporal anti-aliasing resolve; see taa.js for what the uniforms are.
  const RESOLVE_FRAGMENT = `#version 300 es
precision highp float;
uniform sampler2D currentFrame;
uniform sampler2D depth;
uniform sampler2D history;
uniform mat4 reproject;
uniform vec2 jitterNdc;
uniform vec2 size;
uniform float stillSamples;
uniform float movingSamples;
uniform bool historyValid;
out vec4 result;

vec3 toYCoCg(vec3 c) {
  return vec3(0.25 * c.r + 0.5 * c.g + 0.25 * c.b, 0.5 * c.r - 0.5 * c.b, -0.25 * c.r + 0.5 * c.g - 0.25 * c.b);
}
vec3 fromYCoCg(vec3 c) {
  return vec3(c.x + c.y - c.z, c.x + c.z, c.x - c.y - c.z);
}

// Catmull-Rom filtered history from 9 bilinear taps: sharper than one bilinear tap, so the
// history does not blur a little more every frame while the camera moves.
vec4 catmullRom(sampler2D tex, vec2 uv) {
  vec2 position = uv * size;
  vec2 centre = floor(position - 0.5) + 0.5;
  vec2 f = position - centre;
  vec2 w0 = f * (-0.5 + f * (1.0 - 0.5 * f));
  vec2 w1 = 1.0 + f * f * (-2.5 + 1.5 * f);
  vec2 w2 = f * (0.5 + f * (2.0 - 1.5 * f));
  vec2 w3 = f * f * (-0.5 + 0.5 * f);
  vec2 w12 = w1 + w2;
  vec2 t0 = (centre - 1.0) / size;
  vec2 t3 = (centre + 2.0) / size;
  vec2 t12 = (centre + w2 / w12) / size;
  vec4 sum = vec4(0.0);
  sum += textureLod(tex, vec2(t0.x, t0.y), 0.0) * w0.x * w0.y;
  sum += textureLod(tex, vec2(t12.x, t0.y), 0.0) * w12.x * w0.y;
  sum += textureLod(tex, vec2(t3.x, t0.y), 0.0) * w3.x * w0.y;
  sum += textureLod(tex, vec2(t0.x, t12.y), 0.0) * w0.x * w12.y;
  sum += textureLod(tex, vec2(t12.x, t12.y), 0.0) * w12.x * w12.y;
  sum += textureLod(tex, vec2(t3.x, t12.y), 0.0) * w3.x * w12.y;
  sum += textureLod(tex, vec2(t0.x, t3.y), 0.0) * w0.x * w3.y;
  sum += textureLod(tex, vec2(t12.x, t3.y), 0.0) * w12.x * w3.y;
  sum += textureLod(tex, vec2(t3.x, t3.y), 0.0) * w3.x * w3.y;
  return max(sum, vec4(0.0));
}

// Moves the history colour towards the neighbourhood's mean until it lies in the box.
vec3 clipToBox(vec3 colour, vec3 low, vec3 high) {
  vec3 centre = 0.5 * (high + low);
  vec3 extent = 0.5 * (high - low) + 1e-5;
  vec3 offset = colour - centre;
  vec3 ratio = abs(offset / extent);
  float largest = max(ratio.x, max(ratio.y, ratio.z));
  return largest > 1.0 ? centre + offset / largest : colour;
}

void main() {
  ivec2 pixel = ivec2(gl_FragCoord.xy);
  ivec2 last = ivec2(size) - 1;
  vec3 current = texelFetch(currentFrame, pixel, 0).rgb;
  vec3 sum = vec3(0.0), squares = vec3(0.0);
  vec3 low = vec3(1e9), high = vec3(-1e9);
  float closest = 1.0;
  ivec2 closestPixel = pixel;
  for (int dy = -1; dy <= 1; dy++) {
    for (int dx = -1; dx <= 1; dx++) {
      ivec2 q = clamp(pixel + ivec2(dx, dy), ivec2(0), last);
      vec3 s = toYCoCg(texelFetch(currentFrame, q, 0).rgb);
      sum += s;
      squares += s * s;
      low = min(low, s);
      high = max(high, s);
      float z = texelFetch(depth, q, 0).r;
      if (z < closest) {
        closest = z;
        closestPixel = q;
      }
    }
  }
  if (!historyValid) {
    result = vec4(current, 1.0);
    return;
  }
  // Where the surface at this pixel (the nearest one around it, so that edges move with the
  // object in front) was in the previous frame, both without jitter.
  vec2 ndc = (vec2(closestPixel) + 0.5) / size * 2.0 - 1.0;
  vec4 previous = reproject * vec4(ndc, closest * 2.0 - 1.0, 1.0);
  vec2 motion = 0.5 * (previous.xy / previous.w - (ndc - jitterNdc));
  vec2 uv = (vec2(pixel) + 0.5) / size;
  vec2 historyUv = uv + motion;
  if (any(lessThan(historyUv, vec2(0.0))) || any(greaterThan(historyUv, vec2(1.0)))) {
    result = vec4(current, 1.0);
    return;
  }
  float motionPixels = length(motion * size);
  // Still: the history is exact (a static scene), read it as is and average every jittered
  // sample equally up to stillSamples. Moving: Catmull-Rom history, clipped to the variance
  // box of the current neighbourhood, and a shorter memory.
  float moving = clamp((motionPixels - 0.01) * 8.0, 0.0, 1.0);
  vec4 past = moving == 0.0 ? texelFetch(history, pixel, 0) : catmullRom(history, historyUv);
  vec3 pastYCoCg = toYCoCg(past.rgb);
  vec3 mean = sum / 9.0;
  vec3 sigma = sqrt(max(squares / 9.0 - mean * mean, 0.0));
  vec3 box = clipToBox(pastYCoCg, max(low, mean - 1.25 * sigma), min(high, mean + 1.25 * sigma));
  pastYCoCg = mix(pastYCoCg, box, moving);
  float samples = min(past.a + 1.0, mix(stillSamples, movingSamples, moving));
  vec3 blended = mix(fromYCoCg(pastYCoCg), current, 1.0 / samples);
  result = vec4(blended, samples);
}
`;

  Kiln.shaders = {
    LOCATIONS, MODES, sceneVertex, sceneFragment, TEXTURED_VERTEX, texturedFragment, texturedSamplers, PLAIN_VERTEX, PLAIN_FRAGMENT, FULLSCREEN_VERTEX, COPY_FRAGMENT, RESOLVE_FRAGMENT,
  };
})((window.Kiln = window.Kiln || {}));
