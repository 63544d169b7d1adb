//! Read an MCAP file with foxglove's Rust `mcap` crate (indexed summary, zstd chunks) and parse
//! every `json` message with serde_json. Prints one JSON object: per topic the message
//! encoding, the schema encoding, the message count and how many parsed as JSON objects.
use std::collections::BTreeMap;

fn main() {
    let path = std::env::args().nth(1).expect("usage: mcap-rs-check FILE.mcap");
    let file = std::fs::File::open(&path).expect("open");
    let mapped = unsafe { memmap2::Mmap::map(&file) }.expect("mmap");
    let mut topics: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    for message in mcap::MessageStream::new(&mapped).expect("an MCAP file") {
        let message = message.expect("a readable message");
        let ch = &message.channel;
        let entry = topics.entry(ch.topic.clone()).or_insert_with(|| {
            serde_json::json!({
                "encoding": ch.message_encoding,
                "schemaEncoding": ch.schema.as_ref().map(|s| s.encoding.clone()).unwrap_or_default(),
                "messages": 0, "parsed": 0,
            })
        });
        entry["messages"] = (entry["messages"].as_u64().unwrap() + 1).into();
        if ch.message_encoding == "json" {
            if let Ok(serde_json::Value::Object(_)) = serde_json::from_slice(&message.data) {
                entry["parsed"] = (entry["parsed"].as_u64().unwrap() + 1).into();
            }
        }
    }
    println!("{}", serde_json::json!({ "topics": topics }));
}
