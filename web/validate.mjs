// Validate glTF/glb files with the Khronos glTF validator.
// Usage: node validate.mjs FILE.glb [...]; prints one JSON report per file
// ({file, errors, warnings, infos, messages: [first errors and warnings]}),
// exits 1 when any file has an error.
import { readFile } from 'node:fs/promises';
import validator from 'gltf-validator';

let failed = false;
const out = [];
for (const file of process.argv.slice(2)) {
  const bytes = new Uint8Array(await readFile(file));
  const report = await validator.validateBytes(bytes, { uri: file, maxIssues: 100 });
  const issues = report.issues;
  out.push({
    file,
    errors: issues.numErrors,
    warnings: issues.numWarnings,
    infos: issues.numInfos,
    messages: issues.messages.filter((m) => m.severity <= 1).slice(0, 20)
      .map((m) => `${m.severity === 0 ? 'error' : 'warning'} ${m.code} ${m.pointer ?? ''}: ${m.message}`),
    info: report.info,
  });
  failed ||= issues.numErrors > 0;
}
console.log(JSON.stringify(out, null, 1));
process.exit(failed ? 1 : 0);
