// Validate one .gltf/.glb with the Khronos glTF-Validator; print its report as JSON.
// usage: node gltf_validate.js <gltf-validator package folder> <file>
const fs = require("fs");
const path = require("path");
const validator = require(path.resolve(process.argv[2]));
const file = path.resolve(process.argv[3]);
validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
  uri: path.basename(file),
  maxIssues: 200,
  externalResourceFunction: (uri) => new Promise((resolve, reject) => {
    fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)), (err, data) =>
      err ? reject(err.toString()) : resolve(new Uint8Array(data)));
  }),
}).then((report) => console.log(JSON.stringify(report)),
        (error) => { console.error(String(error)); process.exit(2); });
