#!/usr/bin/env node
// Reads recordings with the TypeScript MCAP reader the Foxglove app uses
// (`@mcap/core`), chunks decompressed by the decompressors Foxglove bundles
// (`@foxglove/wasm-lz4`, `@foxglove/wasm-zstd`): nothing else installed.
//
// Install (outside the repository), then run:
//   npm install --prefix /tmp/mcap-ts @mcap/core @foxglove/wasm-lz4 @foxglove/wasm-zstd
//   node bench/scripts/check-readers-ts.mjs --modules /tmp/mcap-ts/node_modules FOLDER_OR_FILE...
// (`--modules` defaults to ./node_modules; MCAP_TS_MODULES=DIR does the same.)
//
// Each file is read twice, as Foxglove opens a file: by the indexed reader (summary,
// chunk and message indexes: how the app opens a local file) and by the stream reader
// (every record front to back, chunk CRCs checked). Every message's JSON payload is
// parsed (Foxglove decodes `json` channels with JSON.parse). Prints per file the
// messages per channel topic; fails (exit 1) when a file cannot be read, a payload does
// not parse, the two readers disagree, or a file holds no telemetry.
import { createRequire } from "node:module";
import fs from "node:fs";
import path from "node:path";

const args = process.argv.slice(2);
let modules = process.env.MCAP_TS_MODULES ?? path.resolve("node_modules");
const inputs = [];
for (let i = 0; i < args.length; i++) {
  if (args[i] === "--modules") modules = args[++i];
  else inputs.push(args[i]);
}
if (inputs.length === 0) {
  console.error("usage: check-readers-ts.mjs [--modules DIR] FOLDER_OR_FILE...");
  process.exit(2);
}
const require = createRequire(path.join(path.resolve(modules), "resolve.js"));
const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const lz4 = require("@foxglove/wasm-lz4");
const zstd = require("@foxglove/wasm-zstd");
await lz4.isLoaded;
await zstd.isLoaded;
const decompressHandlers = {
  lz4: (buffer, size) => lz4(buffer, Number(size)),
  zstd: (buffer, size) => zstd.decompress(buffer, Number(size)),
};
const versions = ["@mcap/core", "@foxglove/wasm-lz4", "@foxglove/wasm-zstd"]
  .map((m) => {
    const pkg = path.join(path.resolve(modules), m, "package.json");
    return `${m} ${JSON.parse(fs.readFileSync(pkg, "utf8")).version}`;
  })
  .join(", ");

function collect(p, out) {
  if (fs.statSync(p).isDirectory()) {
    for (const e of fs.readdirSync(p).sort()) collect(path.join(p, e), out);
  } else if (p.endsWith(".mcap")) {
    out.push(p);
  }
  return out;
}

const decoder = new TextDecoder("utf-8", { fatal: true });

function count(counts, topic, encoding, data) {
  if (encoding === "json") JSON.parse(decoder.decode(data));
  counts.set(topic, (counts.get(topic) ?? 0) + 1);
}

async function indexed(file) {
  const fd = fs.openSync(file, "r");
  try {
    const size = BigInt(fs.fstatSync(fd).size);
    const readable = {
      size: async () => size,
      read: async (offset, length) => {
        const buf = Buffer.alloc(Number(length));
        fs.readSync(fd, buf, 0, buf.length, Number(offset));
        return new Uint8Array(buf.buffer, buf.byteOffset, buf.length);
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    const counts = new Map();
    for await (const m of reader.readMessages()) {
      const ch = reader.channelsById.get(m.channelId);
      count(counts, ch.topic, ch.messageEncoding, m.data);
    }
    return counts;
  } finally {
    fs.closeSync(fd);
  }
}

function streamed(file) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(fs.readFileSync(file));
  const channels = new Map();
  const counts = new Map();
  let ended = false;
  for (let r; (r = reader.nextRecord()); ) {
    if (r.type === "Channel") channels.set(r.id, r);
    else if (r.type === "Message") {
      const ch = channels.get(r.channelId);
      count(counts, ch.topic, ch.messageEncoding, r.data);
    } else if (r.type === "DataEnd") ended = true;
  }
  if (!reader.done()) throw new Error("the stream reader did not reach the end of the file");
  if (!ended) throw new Error("no data end record");
  return counts;
}

const show = (counts) =>
  [...counts.entries()]
    .sort()
    .map(([t, n]) => `${t} ${n}`)
    .join(", ");

const files = inputs.flatMap((p) => collect(p, []));
if (files.length === 0) {
  console.error("no .mcap files under", inputs.join(" "));
  process.exit(2);
}
let failed = 0;
let messages = 0;
for (const file of files) {
  try {
    const a = await indexed(file);
    const b = streamed(file);
    if (show(a) !== show(b)) {
      throw new Error(`indexed reader: ${show(a)}; stream reader: ${show(b)}`);
    }
    if (!a.get("/telemetry")) throw new Error("no /telemetry message");
    for (const n of a.values()) messages += n;
    if (files.length <= 20) console.log(`ok ${file}: ${show(a)}`);
  } catch (e) {
    failed++;
    console.log(`FAIL ${file}: ${e.message ?? e}`);
  }
}
console.log(
  `${files.length - failed} of ${files.length} files read whole by the indexed and the stream ` +
    `reader (${messages} messages, every JSON payload parsed); ${versions}`,
);
process.exit(failed ? 1 : 0);
