// Decoding a Foxglove channel's message against its advertised schema, as a viewer does:
// protobuf with the FileDescriptorSet the channel carries (protobufjs), JSON with its JSON
// Schema (ajv, draft 2020-12). Shared by live_client.cjs and read_mcap.cjs.
"use strict";
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");
const Ajv2020 = require("ajv/dist/2020").default;

const ajv = new Ajv2020({ strict: false, allErrors: false });
const cache = new Map();

// A decoder for (encoding, schemaName, schemaEncoding, schema bytes): data -> error or null.
function decoderFor(encoding, schemaName, schemaEncoding, schemaBytes) {
  const key = [encoding, schemaName, schemaEncoding, Buffer.from(schemaBytes).toString("base64")].join("|");
  if (cache.has(key)) return cache.get(key);
  let decode;
  if (encoding === "protobuf" && schemaEncoding === "protobuf") {
    const set = descriptor.FileDescriptorSet.decode(Buffer.from(schemaBytes));
    const type = protobuf.Root.fromDescriptor(set).lookupType(schemaName);
    decode = (data) => {
      const msg = type.decode(Buffer.from(data));
      return type.verify(msg);
    };
  } else if (encoding === "json" && (schemaEncoding === "jsonschema" || schemaEncoding === "")) {
    const validate = schemaBytes.length
      ? ajv.compile(JSON.parse(Buffer.from(schemaBytes).toString("utf8")))
      : () => true;
    decode = (data) => {
      const value = JSON.parse(Buffer.from(data).toString("utf8"));
      return validate(value) ? null : ajv.errorsText(validate.errors);
    };
  } else {
    decode = () => `no decoder for message encoding ${JSON.stringify(encoding)} with schema ` +
      `encoding ${JSON.stringify(schemaEncoding)}`;
  }
  cache.set(key, decode);
  return decode;
}

module.exports = { decoderFor };
