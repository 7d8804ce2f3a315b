// Validate a glTF 2.0 file (.glb or .gltf) with the Khronos glTF validator and print its
// JSON report on stdout. Exit status: 0 when the validator ran (whatever it found), 2 when
// the validator is missing or the file cannot be read or parsed at all.
//
//   node tests/tools/validate_gltf.mjs FILE [--max-issues N]
//
// The validator is the npm package `gltf-validator` from the project's package.json
// (`npm ci` in the project folder installs it into node_modules/).
import fs from "node:fs";
import path from "node:path";
import { createRequire } from "node:module";

const args = process.argv.slice(2);
if (args.length < 1) {
  console.error("usage: node validate_gltf.mjs FILE [--max-issues N]");
  process.exit(2);
}
const file = args[0];
let maxIssues = 0; // 0: unlimited
const at = args.indexOf("--max-issues");
if (at >= 0) maxIssues = Number(args[at + 1]);

// Resolve gltf-validator from the project folder (two levels up), whatever the cwd.
const here = path.dirname(new URL(import.meta.url).pathname);
const require = createRequire(path.join(here, "..", "..", "package.json"));
let validator;
try {
  validator = require("gltf-validator");
} catch (error) {
  console.error("gltf-validator is not installed: run `npm ci` in the project folder");
  process.exit(2);
}

let data;
try {
  data = new Uint8Array(fs.readFileSync(file));
} catch (error) {
  console.error(`cannot read ${file}: ${error.message}`);
  process.exit(2);
}

const folder = path.dirname(path.resolve(file));
try {
  const report = await validator.validateBytes(data, {
    uri: path.basename(file),
    maxIssues,
    writeTimestamp: false,
    externalResourceFunction: (uri) =>
      new Promise((resolve, reject) => {
        fs.readFile(path.resolve(folder, decodeURIComponent(uri)), (error, bytes) =>
          error ? reject(error.toString()) : resolve(new Uint8Array(bytes)));
      }),
  });
  process.stdout.write(JSON.stringify(report, null, 2) + "\n");
} catch (error) {
  console.error(`validator failed on ${file}: ${error}`);
  process.exit(2);
}
