// Read an MCAP file with @mcap/core (zstd chunks through @mcap/support's decompress handlers)
// and decode every message against its channel's schema as a viewer does (decode.cjs).
// Usage: node read_mcap.cjs FILE.mcap; prints one JSON object: per topic the encodings, the
// message count, how many decoded, the first error.
"use strict";
const fs = require("fs");
const { McapIndexedReader } = require("@mcap/core");
const { loadDecompressHandlers } = require("@mcap/support");
const { decoderFor } = require("./decode.cjs");

async function main() {
  const buf = fs.readFileSync(process.argv[2]);
  const readable = {
    size: async () => BigInt(buf.length),
    read: async (offset, length) => new Uint8Array(buf.buffer, buf.byteOffset + Number(offset), Number(length)),
  };
  const reader = await McapIndexedReader.Initialize({
    readable, decompressHandlers: await loadDecompressHandlers() });
  const topics = {};
  for (const ch of reader.channelsById.values()) {
    const sc = reader.schemasById.get(ch.schemaId);
    topics[ch.topic] = { encoding: ch.messageEncoding, schemaName: sc ? sc.name : "",
      schemaEncoding: sc ? sc.encoding : "", messages: 0, decoded: 0, firstError: null,
      decode: decoderFor(ch.messageEncoding, sc ? sc.name : "", sc ? sc.encoding : "",
                         sc ? sc.data : new Uint8Array()) };
  }
  for await (const m of reader.readMessages()) {
    const t = topics[reader.channelsById.get(m.channelId).topic];
    t.messages += 1;
    let err;
    try { err = t.decode(m.data); } catch (e) { err = String(e); }
    if (err) { if (!t.firstError) t.firstError = err; } else t.decoded += 1;
  }
  for (const t of Object.values(topics)) delete t.decode;
  process.stdout.write(JSON.stringify({ library: reader.header.library, topics }) + "\n");
}

main().catch((e) => { process.stderr.write(String(e && e.stack ? e.stack : e) + "\n"); process.exit(1); });
