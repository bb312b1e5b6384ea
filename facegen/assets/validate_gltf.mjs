// Validate glTF / GLB files with the Khronos glTF-Validator (npm "gltf-validator"), offline.
//
//   node validate_gltf.mjs FILE...
//
// Prints one JSON line per file, in order: {path, numErrors, numWarnings, numInfos, numHints,
// truncated, messages: [{code, message, severity, pointer}], validatorVersion}, or {path, error}
// when the file cannot be read or parsed. The package is looked up in $FACEGEN_GLTF_VALIDATOR
// (an `npm install --prefix` folder), default ${XDG_CACHE_HOME:-~/.cache}/facegen/gltf-validator;
// facegen.assets.gltf_validator installs it there. One process validates all files, so node
// and the validator load once.
import { createRequire } from "node:module";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";

const prefix = process.env.FACEGEN_GLTF_VALIDATOR
  || path.join(process.env.XDG_CACHE_HOME || path.join(os.homedir(), ".cache"), "facegen", "gltf-validator");
// The package is CommonJS and lives outside this script's folder: require it from the prefix.
const validator = createRequire(path.join(prefix, "noop.js"))("gltf-validator");

for (const file of process.argv.slice(2)) {
  let line;
  try {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
      uri: path.basename(file),
      maxIssues: 0, // 0 = report every issue
      writeTimestamp: false,
      // A GLB carries everything; an external URI is reported rather than read.
      externalResourceFunction: (uri) => Promise.reject(`external resource ${uri} not loaded`),
    });
    const issues = report.issues;
    line = {
      path: file,
      numErrors: issues.numErrors,
      numWarnings: issues.numWarnings,
      numInfos: issues.numInfos,
      numHints: issues.numHints,
      truncated: issues.truncated,
      messages: issues.messages.map(({ code, message, severity, pointer }) => ({ code, message, severity, pointer })),
      validatorVersion: report.validatorVersion,
    };
  } catch (err) {
    line = { path: file, error: String(err) };
  }
  process.stdout.write(JSON.stringify(line) + "\n");
}
