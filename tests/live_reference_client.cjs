// The Foxglove WebSocket protocol's reference client (@foxglove/ws-protocol's FoxgloveClient,
// on the `ws` package, offering foxglove.websocket.v1 as it does) watching one topic of the live
// bridge, for tests/test_live.py. It decodes each message's CDR with the schema the channel
// advertises (@foxglove/rosmsg parses the ros2msg text, @foxglove/rosmsg2-serialization reads
// the CDR), as Lichtblick and Foxglove's own app do, and prints one JSON object a line:
//   {"event": "open", "protocol": P}                          the subprotocol the server chose
//   {"event": "advertise", "channels": [{topic, schemaName, encoding, schemaEncoding}, ...]}
//   {"event": "message", "logTime": "ns", "message": {...}}   each decoded message, N of them
// Non-finite floats print as the strings "NaN", "Infinity", "-Infinity" (JSON has none), and
// 64-bit integers as decimal strings. Exit 0 after N messages; 1, with a line on stderr, on an
// error or when nothing more arrived for the timeout.
//
// Usage: node live_reference_client.cjs URL TOPIC N [TIMEOUT_S]   (NODE_PATH: its node_modules)
"use strict";

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const { parse } = require("@foxglove/rosmsg");
const { MessageReader } = require("@foxglove/rosmsg2-serialization");
const WebSocket = require("ws");

const [url, topic, wantText, timeoutText] = process.argv.slice(2);
const want = Number(wantText);
const timeoutMs = 1000 * Number(timeoutText ?? "30");

function print(obj) {
  const json = JSON.stringify(obj, (_key, value) => {
    if (typeof value === "bigint") return value.toString();
    if (typeof value === "number" && !Number.isFinite(value)) return String(value);
    return value;
  });
  process.stdout.write(json + "\n");
}

function fail(why) {
  process.stderr.write(`live_reference_client: ${why}\n`);
  process.exit(1);
}

let timer = setTimeout(() => fail(`nothing for ${timeoutMs / 1000} s`), timeoutMs);
function progress() {
  clearTimeout(timer);
  timer = setTimeout(() => fail(`nothing for ${timeoutMs / 1000} s`), timeoutMs);
}

const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
let reader = null;
let subscription = null;
let received = 0;

client.on("open", () => print({ event: "open", protocol: ws.protocol }));
client.on("error", (err) => fail(`connection error: ${err?.message ?? err}`));
client.on("close", () => {
  if (received < want) fail(`closed after ${received} of ${want} messages`);
});
client.on("advertise", (advertised) => {
  progress();
  print({
    event: "advertise",
    channels: advertised.map((c) => ({
      topic: c.topic, schemaName: c.schemaName, encoding: c.encoding,
      schemaEncoding: c.schemaEncoding, schema: c.schema,
    })),
  });
  const wanted = advertised.find((c) => c.topic === topic);
  if (!wanted || subscription !== null) return;
  if (wanted.encoding !== "cdr" || wanted.schemaEncoding !== "ros2msg") {
    fail(`${topic} is ${wanted.encoding} with a ${wanted.schemaEncoding} schema, not cdr/ros2msg`);
  }
  reader = new MessageReader(parse(wanted.schema, { ros2: true }));
  subscription = client.subscribe(wanted.id);
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  if (subscriptionId !== subscription || received >= want) return;
  progress();
  received += 1;
  print({ event: "message", logTime: timestamp, message: reader.readMessage(data) });
  if (received === want) {
    clearTimeout(timer);
    client.unsubscribe(subscription);
    client.close();
  }
});
