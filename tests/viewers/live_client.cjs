// Two @foxglove/ws-protocol clients on a live `ii mission` view: the first connects at once and
// subscribes to every advertised channel; the second connects once the first has seen LATE_AFTER
// readings (mid-mission) and does the same. Every message is decoded against its channel's
// advertised schema. Also: a client offering only foxglove.websocket.v1 is refused.
// Usage: node live_client.cjs ws://127.0.0.1:PORT LATE_AFTER TIMEOUT_S; prints one JSON object.
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const { decoderFor } = require("./decode.cjs");

const [url, lateAfter, timeoutS] = [process.argv[2], Number(process.argv[3]), Number(process.argv[4])];
const SUBPROTOCOL = "foxglove.sdk.v1";

function watch(name, onMessage) {
  const report = { name, serverInfo: null, channels: {}, closed: false, errors: [] };
  const subs = new Map(); // subscription id -> channel
  const client = new FoxgloveClient({ ws: new WebSocket(url, [SUBPROTOCOL]) });
  client.on("serverInfo", (info) => { report.serverInfo = info.name; });
  client.on("error", (e) => report.errors.push(String(e && e.message ? e.message : e)));
  client.on("close", () => { report.closed = true; });
  client.on("advertise", (channels) => {
    for (const ch of channels) {
      const schemaBytes = ch.schemaEncoding === "protobuf" ? Buffer.from(ch.schema, "base64")
        : Buffer.from(ch.schema || "", "utf8");
      report.channels[ch.topic] = { encoding: ch.encoding, schemaName: ch.schemaName,
        schemaEncoding: ch.schemaEncoding || "", messages: 0, decoded: 0, firstError: null,
        firstAtMs: null };
      const entry = report.channels[ch.topic];
      const decode = decoderFor(ch.encoding, ch.schemaName, ch.schemaEncoding || "", schemaBytes);
      subs.set(client.subscribe(ch.id), { topic: ch.topic, entry, decode });
    }
  });
  const t0 = Date.now();
  client.on("message", ({ subscriptionId, data }) => {
    const sub = subs.get(subscriptionId);
    if (!sub) return;
    const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
    sub.entry.messages += 1;
    if (sub.entry.firstAtMs === null) sub.entry.firstAtMs = Date.now() - t0;
    let err;
    try { err = sub.decode(bytes); } catch (e) { err = String(e); }
    if (err) { if (!sub.entry.firstError) sub.entry.firstError = err; } else sub.entry.decoded += 1;
    if (onMessage) onMessage(sub.topic, sub.entry);
  });
  return { client, report };
}

function refusedOldSubprotocol() {
  return new Promise((resolve) => {
    const ws = new WebSocket(url, ["foxglove.websocket.v1"]);
    ws.on("unexpected-response", (_req, res) => { resolve(`HTTP ${res.statusCode}`); ws.terminate(); });
    ws.on("open", () => { resolve("accepted"); ws.close(); });
    ws.on("error", (e) => resolve(`error: ${e.message}`));
  });
}

async function main() {
  const out = { first: null, late: null, oldSubprotocol: await refusedOldSubprotocol() };
  let late = null;
  const first = watch("first", (topic, entry) => {
    if (topic === "/plot/reading" && entry.messages >= lateAfter && late === null) {
      late = watch("late");
      late.report.startedAfterReadings = entry.messages;
    }
  });
  const deadline = Date.now() + timeoutS * 1000;
  // until the mission's server closes (after its linger) both clients, or the time is up (the
  // two close events come one after the other: stopping at the first's lost the late one's)
  while (Date.now() < deadline && !(first.report.closed && (late === null || late.report.closed))) {
    await new Promise((r) => setTimeout(r, 100));
  }
  out.first = first.report;
  out.late = late ? late.report : null;
  process.stdout.write(JSON.stringify(out) + "\n");
  process.exit(0);
}

main();
