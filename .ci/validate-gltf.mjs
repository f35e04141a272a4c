// Validates GLB files with the Khronos glTF validator; exits non-zero on any error.
// Usage: node .ci/validate-gltf.mjs FILE_OR_DIR...
import { createRequire } from 'module';
import fs from 'fs';
import path from 'path';
const require = createRequire(import.meta.url);
const validator = require('gltf-validator');

const files = process.argv.slice(2).flatMap((p) =>
  fs.statSync(p).isDirectory()
    ? fs.readdirSync(p).filter((f) => f.endsWith('.glb')).map((f) => path.join(p, f))
    : [p]);
if (files.length === 0) {
  console.error('no GLB files to validate');
  process.exit(2);
}
let failed = 0;
for (const f of files) {
  const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(f)));
  const { numErrors, numWarnings, numInfos } = report.issues;
  console.log(`${f}: ${numErrors} errors, ${numWarnings} warnings, ${numInfos} infos`);
  for (const m of report.issues.messages.filter((m) => m.severity <= 1)) {
    console.log(`  ${m.severity === 0 ? 'error' : 'warning'} ${m.code} ${m.pointer ?? ''}: ${m.message}`);
  }
  if (numErrors > 0) failed += 1;
}
process.exit(failed > 0 ? 1 : 0);
