// Runs the Khronos glTF validator on one .glb or .gltf file and prints its JSON report.
//
//   node tests/tools/validate_gltf.mjs PATH
//
// The validator is the npm package gltf-validator, installed by `make` under .tools/ (or the
// folder KILN_GLTF_VALIDATOR names). Exit status: 0 a report was printed (whatever it says),
// 2 bad usage or unreadable file, 3 the validator package is not installed.
import { readFileSync } from "node:fs";
import { createRequire } from "node:module";
import { basename } from "node:path";
import { fileURLToPath } from "node:url";

const path = process.argv[2];
if (!path || process.argv.length > 3) {
  console.error("usage: node validate_gltf.mjs PATH");
  process.exit(2);
}

const packageDir =
  process.env.KILN_GLTF_VALIDATOR ||
  fileURLToPath(new URL("../../.tools/node_modules/gltf-validator", import.meta.url));
let validator;
try {
  validator = createRequire(import.meta.url)(packageDir);
} catch (error) {
  console.error(`gltf-validator not found at ${packageDir}: ${error.message.split("\n")[0]}`);
  process.exit(3);
}

let bytes;
try {
  bytes = new Uint8Array(readFileSync(path));
} catch (error) {
  console.error(`cannot read ${path}: ${error.message}`);
  process.exit(2);
}

const report = await validator.validateBytes(bytes, {
  uri: basename(path),
  maxIssues: 0, // 0: report every issue
  // A Kiln file is one self-contained GLB: any external reference is a fault of the file.
  externalResourceFunction: (uri) => Promise.reject(new Error(`external resource ${uri}`)),
});
process.stdout.write(JSON.stringify(report, null, 2) + "\n");
