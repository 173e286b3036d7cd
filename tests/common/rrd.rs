//! Reading a recording back with the rerun crate, for the tests that check what a `.rrd`
//! holds (a module of its own: only the tests built with the `record` feature use it).

#![allow(dead_code)] // each test file uses its own part

use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};
use std::path::Path;

/// Every message of `path` (recording and blueprint). Panics unless it decodes to the end.
pub fn message_count(path: &Path) -> usize {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut n = 0;
    for msg in DecoderApp::decode_lazy(std::io::BufReader::new(file)) {
        if let Err(e) = msg {
            panic!("{}: {e}", path.display());
        }
        n += 1;
    }
    n
}

/// The chunks of the recording store of `path`, in the order written (the blueprint's are
/// left out). Panics on a file that does not decode.
pub fn recording_chunks(path: &Path) -> Vec<Chunk> {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut chunks = Vec::new();
    for msg in DecoderApp::decode_lazy(std::io::BufReader::new(file)) {
        let msg = msg.unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let LogMsg::ArrowMsg(store_id, arrow) = msg else {
            continue;
        };
        if store_id.is_recording() {
            chunks.push(Chunk::from_arrow_msg(&arrow).unwrap());
        }
    }
    chunks
}
