//! A recording as a Perfetto protobuf trace (`.perfetto-trace`): the same
//! events as [`chrome_json`](crate::recorder::chrome_json), as
//! `perfetto.protos.Trace` bytes that ui.perfetto.dev and trace processor
//! open without their JSON importer.
//!
//! * every process (pid) is a process track, named by its `process_name`
//!   event (`"pid N"` without one);
//! * every `(pid, tid)` with `"X"` slices is a named child track of its
//!   process (the `thread_name` event, `"track N"` without one);
//! * every `(pid, cat, id)` with `"b"`/`"e"` slices is an async child track
//!   of its process;
//! * slices become `TYPE_SLICE_BEGIN` / `TYPE_SLICE_END` track events with
//!   their args as debug annotations, and flow points (`"s"`/`"t"`/`"f"`) the
//!   flow ids of the innermost slice of their track that encloses them.
//!
//! Timestamps stay on `CLOCK_MONOTONIC` (the trace's primary clock), in
//! integer nanoseconds. Slices of one track that overlap without nesting are
//! cut to end with the slice they start in. Events that cannot be placed (a
//! timestamp that is not finite or negative, an `"X"` without a duration or
//! with a negative one, an async event or flow point without id, an async
//! end without begin) are skipped.
//!
//! The encoding is written by hand (varints and length-delimited fields);
//! the field numbers are those of Perfetto's `protos/perfetto/trace/` files,
//! listed in the private `field` module. `bench/perfetto-check/check.sh`
//! decodes a trace with `protoc` against those files.

use std::collections::{BTreeMap, BTreeSet, HashSet};

use serde_json::{Map, Value};

use crate::TraceEvent;

/// Field numbers and enum values of the official protos (proto2), by message.
mod field {
    /// `trace.proto`: `Trace`.
    pub const TRACE_PACKET: u32 = 1;

    // `trace_packet.proto`: `TracePacket`.
    pub const PACKET_TIMESTAMP: u32 = 8;
    pub const PACKET_TIMESTAMP_CLOCK_ID: u32 = 58;
    pub const PACKET_CLOCK_SNAPSHOT: u32 = 6;
    pub const PACKET_TRACK_EVENT: u32 = 11;
    pub const PACKET_TRACK_DESCRIPTOR: u32 = 60;
    pub const PACKET_TRUSTED_SEQUENCE_ID: u32 = 10;
    pub const PACKET_SEQUENCE_FLAGS: u32 = 13;
    pub const PACKET_FIRST_ON_SEQUENCE: u32 = 87;
    /// `TracePacket.SequenceFlags.SEQ_INCREMENTAL_STATE_CLEARED`.
    pub const SEQ_INCREMENTAL_STATE_CLEARED: u64 = 1;

    // `clock_snapshot.proto`: `ClockSnapshot` and its `Clock`.
    pub const SNAPSHOT_CLOCKS: u32 = 1;
    pub const SNAPSHOT_PRIMARY_TRACE_CLOCK: u32 = 2;
    pub const CLOCK_ID: u32 = 1;
    pub const CLOCK_TIMESTAMP: u32 = 2;
    /// `common/builtin_clock.proto`: `BUILTIN_CLOCK_MONOTONIC`.
    pub const BUILTIN_CLOCK_MONOTONIC: u64 = 3;

    // `track_event/track_descriptor.proto`: `TrackDescriptor`.
    pub const TRACK_UUID: u32 = 1;
    pub const TRACK_NAME: u32 = 2;
    pub const TRACK_PROCESS: u32 = 3;
    pub const TRACK_PARENT_UUID: u32 = 5;

    // `track_event/process_descriptor.proto`: `ProcessDescriptor`.
    pub const PROCESS_PID: u32 = 1;
    pub const PROCESS_NAME: u32 = 6;

    // `track_event/track_event.proto`: `TrackEvent`.
    pub const EVENT_DEBUG_ANNOTATIONS: u32 = 4;
    pub const EVENT_TYPE: u32 = 9;
    pub const EVENT_TRACK_UUID: u32 = 11;
    pub const EVENT_CATEGORIES: u32 = 22;
    pub const EVENT_NAME: u32 = 23;
    /// `repeated fixed64`.
    pub const EVENT_FLOW_IDS: u32 = 47;
    /// `repeated fixed64`.
    pub const EVENT_TERMINATING_FLOW_IDS: u32 = 48;
    /// `TrackEvent.Type.TYPE_SLICE_BEGIN`.
    pub const TYPE_SLICE_BEGIN: u64 = 1;
    /// `TrackEvent.Type.TYPE_SLICE_END`.
    pub const TYPE_SLICE_END: u64 = 2;

    // `track_event/debug_annotation.proto`: `DebugAnnotation`.
    pub const ANNOTATION_BOOL: u32 = 2;
    pub const ANNOTATION_UINT: u32 = 3;
    pub const ANNOTATION_INT: u32 = 4;
    pub const ANNOTATION_DOUBLE: u32 = 5;
    pub const ANNOTATION_STRING: u32 = 6;
    pub const ANNOTATION_NAME: u32 = 10;
}

/// The one packet sequence of the trace (0 is invalid).
const SEQUENCE_ID: u64 = 1;

/// Serialises a whole recording (the events of every process, in any order)
/// as the bytes of a `perfetto.protos.Trace`: a `.perfetto-trace` file.
///
/// Never fails: events it cannot place are left out (see the module doc).
pub fn perfetto_trace(events: &[TraceEvent]) -> Vec<u8> {
    let mut process_names: BTreeMap<u32, &str> = BTreeMap::new();
    let mut thread_names: BTreeMap<(u32, u64), &str> = BTreeMap::new();
    let mut pids: BTreeSet<u32> = BTreeSet::new();
    let mut tracks: BTreeMap<TrackKey<'_>, Vec<Slice<'_>>> = BTreeMap::new();
    let mut asyncs: BTreeMap<(u32, &str, u64), Vec<AsyncPoint<'_>>> = BTreeMap::new();
    let mut flows: Vec<FlowPoint> = Vec::new();

    for (order, e) in events.iter().enumerate() {
        match e.ph.as_str() {
            "M" => {
                let Some(Value::String(name)) = e.args.get("name") else {
                    continue;
                };
                match e.name.as_str() {
                    // Every drain repeats the names: the first one stands.
                    "process_name" => {
                        process_names.entry(e.pid).or_insert(name);
                    }
                    "thread_name" => {
                        thread_names.entry((e.pid, e.tid)).or_insert(name);
                    }
                    _ => continue,
                }
                pids.insert(e.pid);
            }
            "X" => {
                let Some(start) = to_ns(e.ts) else { continue };
                let Some(end) = e.dur.and_then(to_ns).and_then(|d| start.checked_add(d)) else {
                    continue;
                };
                pids.insert(e.pid);
                tracks
                    .entry(TrackKey::Thread(e.pid, e.tid))
                    .or_default()
                    .push(Slice::new(e, order, start, end));
            }
            "b" | "e" => {
                let (Some(ts), Some(id)) = (to_ns(e.ts), e.id) else {
                    continue;
                };
                asyncs
                    .entry((e.pid, e.cat.as_str(), id))
                    .or_default()
                    .push(AsyncPoint {
                        ts,
                        order,
                        begin: e.ph == "b",
                        event: e,
                    });
            }
            // Bound to the enclosing slice (`bp: "e"`, all the recorder
            // writes); Chrome's "next slice" binding is not modelled.
            "s" | "t" | "f" => {
                let (Some(ts), Some(id)) = (to_ns(e.ts), e.id) else {
                    continue;
                };
                flows.push(FlowPoint {
                    pid: e.pid,
                    tid: e.tid,
                    ts,
                    id,
                    terminating: e.ph == "f",
                });
            }
            _ => {}
        }
    }
    for ((pid, cat, id), points) in asyncs {
        let slices = pair_async(points);
        if !slices.is_empty() {
            pids.insert(pid);
            tracks.insert(TrackKey::Async(pid, cat, id), slices);
        }
    }

    let mut nested: BTreeMap<TrackKey<'_>, Nested<'_>> = tracks
        .into_iter()
        .map(|(key, slices)| (key, Nested::new(slices)))
        .collect();
    for f in &flows {
        let Some(track) = nested.get_mut(&TrackKey::Thread(f.pid, f.tid)) else {
            continue;
        };
        let Some(i) = track.innermost_at(f.ts) else {
            continue;
        };
        if let Some(slice) = track.slices.get_mut(i) {
            let ids = if f.terminating {
                &mut slice.terminating_flows
            } else {
                &mut slice.flows
            };
            if !ids.contains(&f.id) {
                ids.push(f.id);
            }
        }
    }

    // Descriptors are stamped with the first event's time: trace processor
    // sorts packets by timestamp and they must come before their events.
    let t0 = nested
        .values()
        .filter_map(|t| t.slices.first().map(|s| s.start))
        .min()
        .unwrap_or(0);
    let mut uuids = Uuids::default();
    let process_uuids: BTreeMap<u32, u64> = pids
        .iter()
        .map(|&pid| (pid, uuids.make(&[b"process", &pid.to_le_bytes()])))
        .collect();

    let mut out = Buf::default();
    out.message(field::TRACE_PACKET, |p| clock_snapshot(p, t0));
    for (&pid, &uuid) in &process_uuids {
        let fallback;
        let name = match process_names.get(&pid) {
            Some(n) => *n,
            None => {
                fallback = format!("pid {pid}");
                &fallback
            }
        };
        out.message(field::TRACE_PACKET, |p| {
            packet_header(p, t0);
            p.message(field::PACKET_TRACK_DESCRIPTOR, |d| {
                d.uint(field::TRACK_UUID, uuid);
                d.message(field::TRACK_PROCESS, |pd| {
                    // int32 in the proto; Linux pids fit.
                    if let Ok(pid) = i32::try_from(pid) {
                        pd.int(field::PROCESS_PID, i64::from(pid));
                    }
                    pd.str(field::PROCESS_NAME, name);
                });
            });
        });
    }

    let mut track_uuids: Vec<u64> = Vec::with_capacity(nested.len());
    for (key, track) in &nested {
        let (pid, uuid, name) = match *key {
            TrackKey::Thread(pid, tid) => {
                let uuid = uuids.make(&[b"thread", &pid.to_le_bytes(), &tid.to_le_bytes()]);
                let name = match thread_names.get(&(pid, tid)) {
                    Some(n) => (*n).to_owned(),
                    None => format!("track {tid}"),
                };
                (pid, uuid, name)
            }
            TrackKey::Async(pid, cat, id) => {
                let uuid = uuids.make(&[
                    b"async",
                    &pid.to_le_bytes(),
                    cat.as_bytes(),
                    &id.to_le_bytes(),
                ]);
                // Named by its first slice rather than by id: the viewer
                // merges sibling tracks of one name, so a process's requests
                // share one row with a lane per concurrent request (as the
                // JSON importer shows `b`/`e` slices), where `request <id>`
                // would give every request of a long recording a row.
                let name = track
                    .slices
                    .first()
                    .map_or_else(|| format!("{cat} {id}"), |s| s.name.to_owned());
                (pid, uuid, name)
            }
        };
        track_uuids.push(uuid);
        let parent = process_uuids.get(&pid).copied();
        out.message(field::TRACE_PACKET, |p| {
            packet_header(p, t0);
            p.message(field::PACKET_TRACK_DESCRIPTOR, |d| {
                d.uint(field::TRACK_UUID, uuid);
                if let Some(parent) = parent {
                    d.uint(field::TRACK_PARENT_UUID, parent);
                }
                d.str(field::TRACK_NAME, &name);
            });
        });
    }

    // Each track's edges are in order already; a stable sort by time keeps
    // that order between edges of one track at equal timestamps.
    let mut edges: Vec<(u64, usize, Edge)> = nested
        .values()
        .enumerate()
        .flat_map(|(t, track)| track.edges.iter().map(move |&e| (track.ts(e), t, e)))
        .collect();
    edges.sort_by_key(|&(ts, _, _)| ts);
    let tracks: Vec<&Nested<'_>> = nested.values().collect();
    for (ts, t, edge) in edges {
        let (Some(track), Some(&uuid)) = (tracks.get(t), track_uuids.get(t)) else {
            continue;
        };
        let (slice, begin) = match edge {
            Edge::Begin(i) => (track.slices.get(i), true),
            Edge::End(i) => (track.slices.get(i), false),
        };
        let Some(slice) = slice else { continue };
        out.message(field::TRACE_PACKET, |p| {
            packet_header(p, ts);
            p.message(field::PACKET_TRACK_EVENT, |ev| {
                track_event(ev, uuid, slice, begin);
            });
        });
    }
    out.0
}

/// Microseconds to integer nanoseconds; `None` for what `uint64` cannot hold.
fn to_ns(us: f64) -> Option<u64> {
    let ns = (us * 1e3).round();
    // Below 2^64 (NaN is in no range).
    (0.0..18_446_744_073_709_551_616.0)
        .contains(&ns)
        .then_some(ns as u64)
}

/// A track: a `(pid, tid)` of `"X"` slices, or a `(pid, cat, id)` of async
/// ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum TrackKey<'a> {
    Thread(u32, u64),
    Async(u32, &'a str, u64),
}

#[derive(Debug)]
struct Slice<'a> {
    start: u64,
    end: u64,
    /// Input position: ties between equal spans keep the input's order.
    order: usize,
    name: &'a str,
    cat: &'a str,
    args: Option<&'a Map<String, Value>>,
    /// An async end's args (merged into the slice on import).
    end_args: Option<&'a Map<String, Value>>,
    flows: Vec<u64>,
    terminating_flows: Vec<u64>,
}

impl<'a> Slice<'a> {
    fn new(e: &'a TraceEvent, order: usize, start: u64, end: u64) -> Self {
        Slice {
            start,
            end,
            order,
            name: &e.name,
            cat: &e.cat,
            args: Some(&e.args),
            end_args: None,
            flows: Vec::new(),
            terminating_flows: Vec::new(),
        }
    }
}

#[derive(Debug)]
struct AsyncPoint<'a> {
    ts: u64,
    order: usize,
    begin: bool,
    event: &'a TraceEvent,
}

#[derive(Debug)]
struct FlowPoint {
    pid: u32,
    tid: u64,
    ts: u64,
    id: u64,
    terminating: bool,
}

/// Pairs the begins and ends of one async id into slices: an end closes the
/// latest open begin of its name. At one timestamp, ends first close what
/// was open before it, then begins open, then the remaining ends close
/// those (zero-length slices). Unpaired points are dropped.
fn pair_async(mut points: Vec<AsyncPoint<'_>>) -> Vec<Slice<'_>> {
    fn close<'a>(open: &mut Vec<&AsyncPoint<'a>>, end: &AsyncPoint<'a>) -> Option<Slice<'a>> {
        let i = open.iter().rposition(|b| b.event.name == end.event.name)?;
        let b = open.remove(i);
        let mut s = Slice::new(b.event, b.order, b.ts, end.ts);
        s.end_args = Some(&end.event.args);
        Some(s)
    }
    points.sort_by_key(|p| (p.ts, p.order));
    let mut open: Vec<&AsyncPoint<'_>> = Vec::new();
    let mut slices = Vec::new();
    let mut rest = points.as_slice();
    while let Some(first) = rest.first() {
        let n = rest.iter().take_while(|p| p.ts == first.ts).count();
        let (group, later) = rest.split_at(n);
        rest = later;
        let mut unmatched = Vec::new();
        for end in group.iter().filter(|p| !p.begin) {
            match close(&mut open, end) {
                Some(s) => slices.push(s),
                None => unmatched.push(end),
            }
        }
        open.extend(group.iter().filter(|p| p.begin));
        for end in unmatched {
            slices.extend(close(&mut open, end));
        }
    }
    slices
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Edge {
    Begin(usize),
    End(usize),
}

/// One track's slices, nested: sorted by start (longer first at equal
/// starts), each clipped to end by its parent's end, with the begin/end
/// edges in the order they must be written.
#[derive(Debug)]
struct Nested<'a> {
    slices: Vec<Slice<'a>>,
    parents: Vec<Option<usize>>,
    edges: Vec<Edge>,
}

impl<'a> Nested<'a> {
    fn new(mut slices: Vec<Slice<'a>>) -> Self {
        slices.sort_by(|a, b| {
            a.start
                .cmp(&b.start)
                .then(b.end.cmp(&a.end))
                .then(a.order.cmp(&b.order))
        });
        let mut parents = Vec::with_capacity(slices.len());
        let mut edges = Vec::with_capacity(2 * slices.len());
        let mut stack: Vec<usize> = Vec::new();
        for i in 0..slices.len() {
            let start = slices[i].start;
            // What ends at or before this start ends before it begins.
            while let Some(&top) = stack.last() {
                if slices[top].end > start {
                    break;
                }
                edges.push(Edge::End(top));
                stack.pop();
            }
            let parent = stack.last().copied();
            if let Some(p) = parent {
                // A slice that outlives its parent would end the parent
                // early in the viewer (ends close the innermost slice): it
                // ends with the parent instead.
                let cap = slices[p].end;
                let s = &mut slices[i];
                s.end = s.end.min(cap);
            }
            parents.push(parent);
            edges.push(Edge::Begin(i));
            stack.push(i);
        }
        while let Some(top) = stack.pop() {
            edges.push(Edge::End(top));
        }
        Nested {
            slices,
            parents,
            edges,
        }
    }

    fn ts(&self, edge: Edge) -> u64 {
        match edge {
            Edge::Begin(i) => self.slices.get(i).map_or(0, |s| s.start),
            Edge::End(i) => self.slices.get(i).map_or(0, |s| s.end),
        }
    }

    /// The innermost slice enclosing `ts` (start ≤ ts ≤ end): the last one
    /// in the nesting order. It is the last slice starting at or before
    /// `ts` or one of its ancestors (any other slice that encloses `ts` ends
    /// where a later one starts, at `ts`).
    fn innermost_at(&self, ts: u64) -> Option<usize> {
        let mut i = self
            .slices
            .partition_point(|s| s.start <= ts)
            .checked_sub(1)?;
        loop {
            if self.slices.get(i)?.end >= ts {
                return Some(i);
            }
            i = (*self.parents.get(i)?)?;
        }
    }
}

/// Track uuids: hashes of what names the track, unique within the trace
/// and never 0 (the trace-global track).
#[derive(Debug, Default)]
struct Uuids(HashSet<u64>);

impl Uuids {
    fn make(&mut self, parts: &[&[u8]]) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for part in parts {
            for &b in part.iter().chain(&[0xff]) {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        }
        while h == 0 || !self.0.insert(h) {
            h = h.wrapping_add(1);
        }
        h
    }
}

fn clock_snapshot(p: &mut Buf, t0: u64) {
    p.message(field::PACKET_CLOCK_SNAPSHOT, |c| {
        c.message(field::SNAPSHOT_CLOCKS, |clock| {
            clock.uint(field::CLOCK_ID, field::BUILTIN_CLOCK_MONOTONIC);
            clock.uint(field::CLOCK_TIMESTAMP, t0);
        });
        c.uint(
            field::SNAPSHOT_PRIMARY_TRACE_CLOCK,
            field::BUILTIN_CLOCK_MONOTONIC,
        );
    });
    p.uint(field::PACKET_TRUSTED_SEQUENCE_ID, SEQUENCE_ID);
    // The first packet of the sequence: nothing before it to refer to.
    p.uint(
        field::PACKET_SEQUENCE_FLAGS,
        field::SEQ_INCREMENTAL_STATE_CLEARED,
    );
    p.uint(field::PACKET_FIRST_ON_SEQUENCE, 1);
}

fn packet_header(p: &mut Buf, ts: u64) {
    p.uint(field::PACKET_TIMESTAMP, ts);
    p.uint(
        field::PACKET_TIMESTAMP_CLOCK_ID,
        field::BUILTIN_CLOCK_MONOTONIC,
    );
    p.uint(field::PACKET_TRUSTED_SEQUENCE_ID, SEQUENCE_ID);
}

fn track_event(ev: &mut Buf, uuid: u64, slice: &Slice<'_>, begin: bool) {
    ev.uint(field::EVENT_TRACK_UUID, uuid);
    if !begin {
        ev.uint(field::EVENT_TYPE, field::TYPE_SLICE_END);
        annotations(ev, slice.end_args);
        return;
    }
    ev.uint(field::EVENT_TYPE, field::TYPE_SLICE_BEGIN);
    ev.str(field::EVENT_NAME, slice.name);
    // Chrome's `cat` is a comma-separated list.
    for cat in slice.cat.split(',').filter(|c| !c.is_empty()) {
        ev.str(field::EVENT_CATEGORIES, cat);
    }
    annotations(ev, slice.args);
    // An id is either continued or terminated here, not both.
    for &id in &slice.flows {
        if !slice.terminating_flows.contains(&id) {
            ev.fixed64(field::EVENT_FLOW_IDS, id);
        }
    }
    for &id in &slice.terminating_flows {
        ev.fixed64(field::EVENT_TERMINATING_FLOW_IDS, id);
    }
}

fn annotations(ev: &mut Buf, args: Option<&Map<String, Value>>) {
    for (name, value) in args.into_iter().flatten() {
        ev.message(field::EVENT_DEBUG_ANNOTATIONS, |a| {
            a.str(field::ANNOTATION_NAME, name);
            match value {
                Value::Bool(b) => a.uint(field::ANNOTATION_BOOL, u64::from(*b)),
                Value::Number(n) => {
                    if let Some(i) = n.as_i64() {
                        a.int(field::ANNOTATION_INT, i);
                    } else if let Some(u) = n.as_u64() {
                        a.uint(field::ANNOTATION_UINT, u);
                    } else {
                        a.fixed64(
                            field::ANNOTATION_DOUBLE,
                            n.as_f64().unwrap_or(f64::NAN).to_bits(),
                        );
                    }
                }
                Value::String(s) => a.str(field::ANNOTATION_STRING, s),
                // Arrays, objects and null: their JSON text.
                other => a.str(field::ANNOTATION_STRING, &other.to_string()),
            }
        });
    }
}

/// Protobuf wire-format writer.
#[derive(Debug, Default)]
struct Buf(Vec<u8>);

impl Buf {
    const VARINT: u8 = 0;
    const FIXED64: u8 = 1;
    const LEN: u8 = 2;

    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.0.push((v as u8) | 0x80);
            v >>= 7;
        }
        self.0.push(v as u8);
    }

    fn key(&mut self, field: u32, wire: u8) {
        self.varint((u64::from(field) << 3) | u64::from(wire));
    }

    /// `uint32`, `uint64`, `bool` and enum fields.
    fn uint(&mut self, field: u32, v: u64) {
        self.key(field, Self::VARINT);
        self.varint(v);
    }

    /// `int32` and `int64` fields: two's complement, negatives take 10 bytes.
    fn int(&mut self, field: u32, v: i64) {
        self.uint(field, v as u64);
    }

    /// `fixed64` fields (and `double`, by its bits).
    fn fixed64(&mut self, field: u32, v: u64) {
        self.key(field, Self::FIXED64);
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    fn bytes(&mut self, field: u32, b: &[u8]) {
        self.key(field, Self::LEN);
        self.varint(b.len() as u64);
        self.0.extend_from_slice(b);
    }

    fn str(&mut self, field: u32, s: &str) {
        self.bytes(field, s.as_bytes());
    }

    /// A nested message, written by `body`.
    fn message(&mut self, field: u32, body: impl FnOnce(&mut Buf)) {
        let mut inner = Buf::default();
        body(&mut inner);
        self.bytes(field, &inner.0);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde_json::json;

    // ---- A generic protobuf wire-format reader. ----

    #[derive(Debug, Clone, PartialEq)]
    enum Wire {
        Varint(u64),
        Fixed64(u64),
        Len(Vec<u8>),
        Fixed32(u32),
    }

    fn read_varint(buf: &[u8], pos: &mut usize) -> u64 {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let b = buf[*pos];
            *pos += 1;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return v;
            }
        }
        panic!("varint longer than 10 bytes");
    }

    /// Every field of one message, in order; panics on malformed input.
    fn parse(buf: &[u8]) -> Vec<(u32, Wire)> {
        let mut pos = 0;
        let mut out = Vec::new();
        while pos < buf.len() {
            let key = read_varint(buf, &mut pos);
            let field = u32::try_from(key >> 3).unwrap();
            assert!(field > 0, "field 0 at {pos}");
            let value = match key & 7 {
                0 => Wire::Varint(read_varint(buf, &mut pos)),
                1 => {
                    let b: [u8; 8] = buf[pos..pos + 8].try_into().unwrap();
                    pos += 8;
                    Wire::Fixed64(u64::from_le_bytes(b))
                }
                2 => {
                    let n = usize::try_from(read_varint(buf, &mut pos)).unwrap();
                    let b = buf[pos..pos + n].to_vec();
                    pos += n;
                    Wire::Len(b)
                }
                5 => {
                    let b: [u8; 4] = buf[pos..pos + 4].try_into().unwrap();
                    pos += 4;
                    Wire::Fixed32(u32::from_le_bytes(b))
                }
                w => panic!("wire type {w} at {pos}"),
            };
            out.push((field, value));
        }
        out
    }

    /// The fields of a message with typed access.
    #[derive(Debug, Clone)]
    struct Msg(Vec<(u32, Wire)>);

    impl Msg {
        fn of(buf: &[u8]) -> Msg {
            Msg(parse(buf))
        }
        fn all(&self, f: u32) -> impl Iterator<Item = &Wire> {
            self.0.iter().filter(move |(n, _)| *n == f).map(|(_, w)| w)
        }
        fn one(&self, f: u32) -> Option<&Wire> {
            let mut it = self.all(f);
            let w = it.next();
            assert!(it.next().is_none(), "field {f} repeated in {self:?}");
            w
        }
        fn uint(&self, f: u32) -> Option<u64> {
            self.one(f).map(|w| match w {
                Wire::Varint(v) => *v,
                w => panic!("field {f} is not a varint: {w:?}"),
            })
        }
        fn msg(&self, f: u32) -> Option<Msg> {
            self.one(f).map(|w| match w {
                Wire::Len(b) => Msg::of(b),
                w => panic!("field {f} is not length-delimited: {w:?}"),
            })
        }
        fn msgs(&self, f: u32) -> Vec<Msg> {
            self.all(f)
                .map(|w| match w {
                    Wire::Len(b) => Msg::of(b),
                    w => panic!("field {f} is not length-delimited: {w:?}"),
                })
                .collect()
        }
        fn str(&self, f: u32) -> Option<String> {
            self.one(f).map(|w| match w {
                Wire::Len(b) => String::from_utf8(b.clone()).unwrap(),
                w => panic!("field {f} is not a string: {w:?}"),
            })
        }
        fn strs(&self, f: u32) -> Vec<String> {
            self.all(f)
                .map(|w| match w {
                    Wire::Len(b) => String::from_utf8(b.clone()).unwrap(),
                    w => panic!("field {f} is not a string: {w:?}"),
                })
                .collect()
        }
        fn fixed64s(&self, f: u32) -> Vec<u64> {
            self.all(f)
                .map(|w| match w {
                    Wire::Fixed64(v) => *v,
                    w => panic!("field {f} is not fixed64: {w:?}"),
                })
                .collect()
        }
        fn numbers(&self) -> BTreeSet<u32> {
            self.0.iter().map(|(n, _)| *n).collect()
        }
    }

    // Field numbers restated from the protos, so that a wrong constant in the
    // writer shows up here rather than cancelling out.
    const PACKET: u32 = 1;
    const P_TS: u32 = 8;
    const P_CLOCK_ID: u32 = 58;
    const P_SEQ: u32 = 10;
    const P_FLAGS: u32 = 13;
    const P_FIRST: u32 = 87;
    const P_SNAPSHOT: u32 = 6;
    const P_EVENT: u32 = 11;
    const P_DESC: u32 = 60;
    const D_UUID: u32 = 1;
    const D_NAME: u32 = 2;
    const D_PROCESS: u32 = 3;
    const D_PARENT: u32 = 5;
    const PD_PID: u32 = 1;
    const PD_NAME: u32 = 6;
    const E_ANN: u32 = 4;
    const E_TYPE: u32 = 9;
    const E_TRACK: u32 = 11;
    const E_CATS: u32 = 22;
    const E_NAME: u32 = 23;
    const E_FLOWS: u32 = 47;
    const E_TERM: u32 = 48;

    #[derive(Debug, Clone)]
    struct Desc {
        uuid: u64,
        parent: Option<u64>,
        name: Option<String>,
        pid: Option<u64>,
        process_name: Option<String>,
    }

    #[derive(Debug, Clone)]
    struct Ev {
        ts: u64,
        track: u64,
        begin: bool,
        name: Option<String>,
        cats: Vec<String>,
        ann: Vec<Msg>,
        flows: Vec<u64>,
        term: Vec<u64>,
    }

    #[derive(Debug)]
    struct Decoded {
        packets: usize,
        snapshot: Msg,
        descs: Vec<Desc>,
        events: Vec<Ev>,
    }

    impl Decoded {
        fn of(bytes: &[u8]) -> Decoded {
            let trace = Msg::of(bytes);
            assert_eq!(trace.numbers(), BTreeSet::from([PACKET]), "Trace fields");
            let packets = trace.msgs(PACKET);
            let first = &packets[0];
            let snapshot = first.msg(P_SNAPSHOT).expect("clock snapshot first");
            assert_eq!(first.uint(P_SEQ), Some(1));
            assert_eq!(first.uint(P_FLAGS), Some(1), "incremental state cleared");
            assert_eq!(first.uint(P_FIRST), Some(1));
            let mut descs = Vec::new();
            let mut events = Vec::new();
            let mut seen_event = false;
            for p in &packets[1..] {
                assert!(p.msg(P_SNAPSHOT).is_none());
                assert_eq!(p.uint(P_CLOCK_ID), Some(3), "MONOTONIC");
                assert_eq!(p.uint(P_SEQ), Some(1));
                let ts = p.uint(P_TS).expect("timestamp");
                match (p.msg(P_DESC), p.msg(P_EVENT)) {
                    (Some(d), None) => {
                        assert!(!seen_event, "descriptor after an event");
                        descs.push(Desc {
                            uuid: d.uint(D_UUID).unwrap(),
                            parent: d.uint(D_PARENT),
                            name: d.str(D_NAME),
                            pid: d.msg(D_PROCESS).and_then(|pd| pd.uint(PD_PID)),
                            process_name: d.msg(D_PROCESS).and_then(|pd| pd.str(PD_NAME)),
                        });
                    }
                    (None, Some(e)) => {
                        seen_event = true;
                        let ty = e.uint(E_TYPE).unwrap();
                        assert!(ty == 1 || ty == 2, "type {ty}");
                        events.push(Ev {
                            ts,
                            track: e.uint(E_TRACK).unwrap(),
                            begin: ty == 1,
                            name: e.str(E_NAME),
                            cats: e.strs(E_CATS),
                            ann: e.msgs(E_ANN),
                            flows: e.fixed64s(E_FLOWS),
                            term: e.fixed64s(E_TERM),
                        });
                    }
                    other => panic!("packet neither descriptor nor event: {other:?}"),
                }
            }
            Decoded {
                packets: packets.len(),
                snapshot,
                descs,
                events,
            }
        }

        fn process(&self, pid: u64) -> &Desc {
            self.descs.iter().find(|d| d.pid == Some(pid)).unwrap()
        }

        fn track(&self, pid: u64, name: &str) -> &Desc {
            let parent = self.process(pid).uuid;
            let found: Vec<&Desc> = self
                .descs
                .iter()
                .filter(|d| d.parent == Some(parent) && d.name.as_deref() == Some(name))
                .collect();
            assert_eq!(found.len(), 1, "{name} of {pid}: {:?}", self.descs);
            found[0]
        }

        /// A track's slices as (name, begin ns, end ns), checking that its
        /// begins and ends balance and nest; in begin order.
        fn slices(&self, track: u64) -> Vec<(String, u64, u64)> {
            let mut stack: Vec<(String, u64)> = Vec::new();
            let mut out = Vec::new();
            for e in self.events.iter().filter(|e| e.track == track) {
                if e.begin {
                    stack.push((e.name.clone().unwrap(), e.ts));
                    out.push((e.name.clone().unwrap(), e.ts, u64::MAX));
                } else {
                    assert!(e.name.is_none(), "ends carry no name");
                    let (name, start) = stack.pop().expect("end without begin");
                    assert!(e.ts >= start);
                    let slot = out
                        .iter_mut()
                        .rev()
                        .find(|(n, s, end)| *n == name && *s == start && *end == u64::MAX)
                        .unwrap();
                    slot.2 = e.ts;
                }
            }
            assert!(stack.is_empty(), "unclosed {stack:?}");
            out
        }

        fn begin(&self, track: u64, name: &str) -> &Ev {
            let found: Vec<&Ev> = self
                .events
                .iter()
                .filter(|e| e.track == track && e.begin && e.name.as_deref() == Some(name))
                .collect();
            assert_eq!(found.len(), 1, "{name}");
            found[0]
        }
    }

    fn ev(ph: &str, name: &str, pid: u32, tid: u64, ts: f64) -> TraceEvent {
        TraceEvent {
            name: name.into(),
            cat: String::new(),
            ph: ph.into(),
            ts,
            dur: None,
            pid,
            tid,
            id: None,
            bp: None,
            args: Map::new(),
        }
    }

    fn x(name: &str, pid: u32, tid: u64, ts: f64, dur: f64) -> TraceEvent {
        TraceEvent {
            dur: Some(dur),
            ..ev("X", name, pid, tid, ts)
        }
    }

    fn meta(what: &str, pid: u32, tid: u64, value: &str) -> TraceEvent {
        let mut e = ev("M", what, pid, tid, 0.0);
        e.args.insert("name".into(), value.into());
        e
    }

    fn asy(ph: &str, name: &str, pid: u32, id: u64, ts: f64) -> TraceEvent {
        TraceEvent {
            cat: "request".into(),
            id: Some(id),
            ..ev(ph, name, pid, 0, ts)
        }
    }

    fn flow(ph: &str, pid: u32, tid: u64, id: u64, ts: f64) -> TraceEvent {
        TraceEvent {
            cat: "flow".into(),
            id: Some(id),
            bp: Some("e".into()),
            ..ev(ph, "request", pid, tid, ts)
        }
    }

    const CLIENT: u32 = 100;
    const DAEMON: u32 = 200;

    /// A client (pid 100) and a daemon (pid 200) with one request (flow 42)
    /// going client → daemon → client, and a second flow (43) within the
    /// daemon's engine.
    fn sample() -> Vec<TraceEvent> {
        let mut submit = x("submit", CLIENT, 1, 1000.0, 10.0);
        submit.cat = "client,io".into();
        submit.args.insert("frame".into(), json!(7));
        let mut unit = x("unit", DAEMON, 2, 1030.0, 40.0);
        for (k, v) in [
            ("stage", json!("features")),
            ("iters", json!(3)),
            ("ratio", json!(0.5)),
            ("ok", json!(true)),
            ("big", json!(u64::MAX)),
            ("neg", json!(-4)),
            ("nested", json!({"a": [1, 2]})),
        ] {
            unit.args.insert(k.into(), v);
        }
        let mut request = asy("b", "request", DAEMON, 42, 1015.0);
        request.args.insert("client".into(), json!("c1"));
        vec![
            // Not in time order, as batches of two processes arrive.
            meta("process_name", DAEMON, 0, "s2m2d"),
            meta("thread_name", DAEMON, 1, "receive"),
            meta("thread_name", DAEMON, 2, "engine"),
            unit,
            x("features", DAEMON, 2, 1030.0, 10.0),
            x("refine", DAEMON, 2, 1040.0, 30.0),
            x("mark", DAEMON, 2, 1070.0, 0.0),
            x("tick", DAEMON, 2, 1050.0, 0.0),
            x("receive", DAEMON, 1, 1020.0, 5.0),
            request,
            asy("e", "request", DAEMON, 42, 1090.0),
            asy("b", "queue", DAEMON, 42, 1020.0),
            asy("e", "queue", DAEMON, 42, 1030.0),
            asy("e", "request", DAEMON, 43, 1075.0),
            asy("b", "request", DAEMON, 43, 1032.0),
            flow("t", DAEMON, 1, 42, 1020.0),
            flow("t", DAEMON, 2, 42, 1050.0),
            flow("t", DAEMON, 2, 43, 1035.0),
            flow("f", DAEMON, 2, 43, 1070.0),
            // No slice encloses these: dropped.
            flow("t", DAEMON, 2, 44, 1080.0),
            flow("s", DAEMON, 9, 45, 1000.0),
            meta("process_name", CLIENT, 0, "s2m2 client"),
            meta("thread_name", CLIENT, 1, "main"),
            submit,
            x("read", CLIENT, 1, 1100.0, 5.0),
            flow("s", CLIENT, 1, 42, 1000.0),
            flow("f", CLIENT, 1, 42, 1102.5),
            asy("b", "request", CLIENT, 42, 1000.0),
            asy("e", "request", CLIENT, 42, 1105.0),
            // The recorder repeats the names at every drain.
            meta("process_name", DAEMON, 0, "s2m2d"),
        ]
    }

    const US: u64 = 1000;

    #[test]
    fn descriptors_name_processes_and_their_tracks() {
        let t = Decoded::of(&perfetto_trace(&sample()));
        // Snapshot + 2 processes + 3 thread tracks + 3 async tracks + 2 edges
        // for each of 8 X and 4 async slices.
        assert_eq!(t.packets, 1 + 2 + 3 + 3 + 2 * (8 + 4));
        assert_eq!(t.descs.len(), 2 + 3 + 3);
        let client = t.process(u64::from(CLIENT));
        let daemon = t.process(u64::from(DAEMON));
        assert_eq!(client.process_name.as_deref(), Some("s2m2 client"));
        assert_eq!(daemon.process_name.as_deref(), Some("s2m2d"));
        assert_eq!((client.parent, daemon.parent), (None, None));
        assert_ne!(client.uuid, daemon.uuid);
        for (pid, name) in [
            (CLIENT, "main"),
            (DAEMON, "receive"),
            (DAEMON, "engine"),
            (CLIENT, "request"),
        ] {
            let d = t.track(u64::from(pid), name);
            assert!(d.pid.is_none() && d.process_name.is_none());
        }
        // The daemon's two requests: two tracks of one name.
        let daemon_requests = t
            .descs
            .iter()
            .filter(|d| d.parent == Some(daemon.uuid) && d.name.as_deref() == Some("request"))
            .count();
        assert_eq!(daemon_requests, 2);
        let uuids: BTreeSet<u64> = t.descs.iter().map(|d| d.uuid).collect();
        assert_eq!(uuids.len(), t.descs.len(), "unique uuids");
        assert!(!uuids.contains(&0));
        // Every event is on a described child track.
        for e in &t.events {
            let d = t.descs.iter().find(|d| d.uuid == e.track).unwrap();
            assert!(d.parent.is_some());
        }
    }

    #[test]
    fn clock_snapshot_declares_monotonic_from_the_first_event() {
        let t = Decoded::of(&perfetto_trace(&sample()));
        let clocks = t.snapshot.msgs(1);
        assert_eq!(clocks.len(), 1);
        assert_eq!(clocks[0].uint(1), Some(3));
        assert_eq!(clocks[0].uint(2), Some(1000 * US));
        assert_eq!(t.snapshot.uint(2), Some(3), "primary_trace_clock");
        // Packets are in time order.
        let ts: Vec<u64> = t.events.iter().map(|e| e.ts).collect();
        assert!(ts.windows(2).all(|w| w[0] <= w[1]), "{ts:?}");
    }

    #[test]
    fn slices_nest_in_order_on_each_track() {
        let t = Decoded::of(&perfetto_trace(&sample()));
        let engine = t.track(u64::from(DAEMON), "engine").uuid;
        let s = |n: &str, a: u64, b: u64| (n.to_owned(), a * US, b * US);
        assert_eq!(
            t.slices(engine),
            [
                s("unit", 1030, 1070),
                s("features", 1030, 1040),
                s("refine", 1040, 1070),
                s("tick", 1050, 1050),
                s("mark", 1070, 1070),
            ]
        );
        // The exact edge order: at equal times ends before begins, the
        // enclosing slice outside, a zero-length slice begin then end.
        let order: Vec<(bool, u64)> = t
            .events
            .iter()
            .filter(|e| e.track == engine)
            .map(|e| (e.begin, e.ts / US))
            .collect();
        assert_eq!(
            order,
            [
                (true, 1030),
                (true, 1030),
                (false, 1040),
                (true, 1040),
                (true, 1050),
                (false, 1050),
                (false, 1070),
                (false, 1070),
                (true, 1070),
                (false, 1070),
            ]
        );
        let main = t.track(u64::from(CLIENT), "main").uuid;
        assert_eq!(
            t.slices(main),
            [s("submit", 1000, 1010), s("read", 1100, 1105)]
        );
        // Async: the request encloses its queue slice; the second request
        // (begin and end given in reverse) is its own track.
        let daemon = t.process(u64::from(DAEMON)).uuid;
        let mut requests: Vec<Vec<(String, u64, u64)>> = t
            .descs
            .iter()
            .filter(|d| d.parent == Some(daemon) && d.name.as_deref() == Some("request"))
            .map(|d| t.slices(d.uuid))
            .collect();
        requests.sort();
        assert_eq!(
            requests,
            [
                vec![s("request", 1015, 1090), s("queue", 1020, 1030)],
                vec![s("request", 1032, 1075)],
            ]
        );
        for d in &t.descs {
            t.slices(d.uuid);
        }
    }

    #[test]
    fn flows_bind_to_the_innermost_enclosing_slice() {
        let t = Decoded::of(&perfetto_trace(&sample()));
        let main = t.track(u64::from(CLIENT), "main").uuid;
        let receive = t.track(u64::from(DAEMON), "receive").uuid;
        let engine = t.track(u64::from(DAEMON), "engine").uuid;
        let flows = |track, name| {
            let e = t.begin(track, name);
            (e.flows.clone(), e.term.clone())
        };
        assert_eq!(flows(main, "submit"), (vec![42], vec![]));
        assert_eq!(flows(main, "read"), (vec![], vec![42]));
        assert_eq!(flows(receive, "receive"), (vec![42], vec![]));
        // 1050 is in unit and refine, and the zero-length tick at 1050.
        assert_eq!(flows(engine, "tick"), (vec![42], vec![]));
        assert_eq!(flows(engine, "features"), (vec![43], vec![]));
        // 1070 is the end of unit and refine and the zero-length mark.
        assert_eq!(flows(engine, "mark"), (vec![], vec![43]));
        for name in ["unit", "refine"] {
            assert_eq!(flows(engine, name), (vec![], vec![]));
        }
        // 44 and 45 had no slice; ends carry no flows.
        let all: BTreeSet<u64> = t
            .events
            .iter()
            .flat_map(|e| {
                assert!(e.begin || (e.flows.is_empty() && e.term.is_empty()));
                e.flows.iter().chain(&e.term).copied()
            })
            .collect();
        assert_eq!(all, BTreeSet::from([42, 43]));
    }

    #[test]
    fn args_become_typed_debug_annotations() {
        let t = Decoded::of(&perfetto_trace(&sample()));
        let engine = t.track(u64::from(DAEMON), "engine").uuid;
        let unit = t.begin(engine, "unit");
        let ann: BTreeMap<String, (u32, Wire)> = unit
            .ann
            .iter()
            .map(|a| {
                let name = a.str(10).unwrap();
                let values: Vec<&(u32, Wire)> = a.0.iter().filter(|(n, _)| *n != 10).collect();
                assert_eq!(values.len(), 1, "{name}: {a:?}");
                (name, values[0].clone())
            })
            .collect();
        let want = BTreeMap::from([
            ("stage".to_owned(), (6, Wire::Len(b"features".to_vec()))),
            ("iters".to_owned(), (4, Wire::Varint(3))),
            ("ratio".to_owned(), (5, Wire::Fixed64(0.5f64.to_bits()))),
            ("ok".to_owned(), (2, Wire::Varint(1))),
            ("big".to_owned(), (3, Wire::Varint(u64::MAX))),
            ("neg".to_owned(), (4, Wire::Varint((-4i64) as u64))),
            (
                "nested".to_owned(),
                (6, Wire::Len(br#"{"a":[1,2]}"#.to_vec())),
            ),
        ]);
        assert_eq!(ann, want);
        let main = t.track(u64::from(CLIENT), "main").uuid;
        let submit = t.begin(main, "submit");
        assert_eq!(submit.cats, ["client", "io"]);
        assert_eq!(submit.ann.len(), 1);
        assert!(t.begin(engine, "refine").cats.is_empty());
        let daemon = t.process(u64::from(DAEMON)).uuid;
        let request = t
            .events
            .iter()
            .find(|e| {
                e.begin
                    && t.descs
                        .iter()
                        .any(|d| d.uuid == e.track && d.parent == Some(daemon))
                    && e.ts == 1015 * US
            })
            .unwrap();
        assert_eq!(request.cats, ["request"]);
        assert_eq!(request.ann[0].str(10).as_deref(), Some("client"));
        assert_eq!(request.ann[0].str(6).as_deref(), Some("c1"));
    }

    #[test]
    fn input_order_does_not_matter() {
        let mut reversed = sample();
        reversed.reverse();
        assert_eq!(perfetto_trace(&reversed), perfetto_trace(&sample()));
    }

    #[test]
    fn malformed_events_are_skipped() {
        let good = perfetto_trace(&sample());
        let mut events = sample();
        let mut no_dur = x("no dur", DAEMON, 2, 1031.0, 1.0);
        no_dur.dur = None;
        let mut b_no_id = asy("b", "request", DAEMON, 50, 1010.0);
        b_no_id.id = None;
        let mut e_no_id = asy("e", "request", DAEMON, 50, 1011.0);
        e_no_id.id = None;
        let mut flow_no_id = flow("t", DAEMON, 2, 0, 1031.0);
        flow_no_id.id = None;
        let mut bad_meta = meta("thread_name", DAEMON, 2, "x");
        bad_meta.args.insert("name".into(), json!(5));
        let bad = [
            x("nan", DAEMON, 2, f64::NAN, 1.0),
            x("inf", DAEMON, 2, f64::INFINITY, 1.0),
            x("negative ts", DAEMON, 2, -5.0, 1.0),
            x("negative dur", DAEMON, 2, 1031.0, -1.0),
            x("nan dur", DAEMON, 2, 1031.0, f64::NAN),
            x("overflow", DAEMON, 2, 1.8e16, 1.8e16),
            no_dur,
            b_no_id,
            e_no_id,
            flow_no_id,
            bad_meta,
            // An end without begin, and an end before its begin.
            asy("e", "queue", DAEMON, 43, 1040.0),
            asy("e", "late", DAEMON, 60, 1000.0),
            asy("b", "late", DAEMON, 60, 1001.0),
            ev("?", "unknown phase", DAEMON, 2, 1031.0),
        ];
        for (i, e) in bad.into_iter().enumerate() {
            events.insert(i * 2, e);
        }
        assert_eq!(perfetto_trace(&events), good);
        // Nothing at all is still a trace: the clock snapshot.
        let empty = Decoded::of(&perfetto_trace(&[]));
        assert_eq!(empty.packets, 1);
    }

    #[test]
    fn overlapping_slices_are_clipped_to_nest() {
        let events = [
            x("a", 1, 1, 0.0, 10.0),
            x("b", 1, 1, 5.0, 10.0),
            x("c", 1, 1, 12.0, 1.0),
            // Equal spans keep the input order, the first outside.
            x("d", 1, 1, 20.0, 2.0),
            x("e", 1, 1, 20.0, 2.0),
        ];
        let t = Decoded::of(&perfetto_trace(&events));
        let track = t.track(1, "track 1").uuid;
        let s = |n: &str, a: u64, b: u64| (n.to_owned(), a * US, b * US);
        assert_eq!(
            t.slices(track),
            [
                s("a", 0, 10),
                s("b", 5, 10),
                s("c", 12, 13),
                s("d", 20, 22),
                s("e", 20, 22),
            ]
        );
        assert_eq!(t.process(1).process_name.as_deref(), Some("pid 1"));
    }

    #[test]
    fn async_zero_length_and_back_to_back_slices_pair() {
        let events = [
            asy("b", "q", 1, 5, 0.0),
            asy("e", "q", 1, 5, 10.0),
            asy("b", "q", 1, 5, 10.0),
            asy("e", "q", 1, 5, 10.0),
            asy("b", "q", 1, 5, 10.0),
            asy("e", "q", 1, 5, 20.0),
        ];
        let t = Decoded::of(&perfetto_trace(&events));
        let track = t.track(1, "q").uuid;
        let got: Vec<(u64, u64)> = t.slices(track).iter().map(|s| (s.1, s.2)).collect();
        // Two back-to-back slices and one zero-length one at 10.
        assert_eq!(got.len(), 3, "{got:?}");
        assert!(got.contains(&(0, 10 * US)) && got.contains(&(10 * US, 10 * US)));
        assert!(got.contains(&(10 * US, 20 * US)));
    }

    #[test]
    fn microseconds_round_to_nanoseconds() {
        assert_eq!(to_ns(1.0004), Some(1000));
        assert_eq!(to_ns(1.0006), Some(1001));
        // A CLOCK_MONOTONIC reading of a long uptime, as the recorder
        // writes it (ns / 1e3), comes back exact.
        let ns = 987_654_321_012_345u64;
        assert_eq!(to_ns(ns as f64 / 1e3), Some(ns));
        assert_eq!(to_ns(-0.0001), Some(0));
        assert_eq!(to_ns(-1.0), None);
        assert_eq!(to_ns(f64::NAN), None);
        assert_eq!(to_ns(2e16), None);
    }

    #[test]
    fn varints_and_fixed64_are_little_endian_base_128() {
        let mut b = Buf::default();
        b.uint(1, 300);
        b.int(2, -1);
        b.fixed64(47, 0x0102_0304_0506_0708);
        b.str(3, "hi");
        let mut want = vec![0x08, 0xac, 0x02, 0x10];
        want.extend([0xff; 9]);
        want.push(0x01);
        want.extend([0xf9, 0x02, 8, 7, 6, 5, 4, 3, 2, 1]);
        want.extend([0x1a, 2, b'h', b'i']);
        assert_eq!(b.0, want);
        assert_eq!(
            parse(&b.0),
            [
                (1, Wire::Varint(300)),
                (2, Wire::Varint(u64::MAX)),
                (47, Wire::Fixed64(0x0102_0304_0506_0708)),
                (3, Wire::Len(b"hi".to_vec())),
            ]
        );
        assert_eq!(parse(&[0x25, 1, 0, 0, 0]), [(4, Wire::Fixed32(1))]);
    }

    fn arbitrary_event() -> impl proptest::strategy::Strategy<Value = TraceEvent> {
        use proptest::prelude::*;
        let time = prop_oneof![
            (0u32..8).prop_map(|t| f64::from(t) * 10.0),
            Just(f64::NAN),
            Just(-10.0),
            Just(f64::INFINITY),
        ];
        let dur = prop_oneof![
            Just(None),
            (0u32..4).prop_map(|d| Some(f64::from(d) * 10.0)),
            Just(Some(-1.0)),
        ];
        let ph = prop::sample::select(vec!["X", "b", "e", "s", "t", "f", "M"]);
        (
            ph,
            prop::sample::select(vec!["a", "b", "thread_name"]),
            1u32..3,
            0u64..3,
            time,
            dur,
            prop::option::of(0u64..3),
        )
            .prop_map(|(ph, name, pid, tid, ts, dur, id)| {
                let mut e = ev(ph, name, pid, tid, ts);
                e.dur = dur;
                e.id = id;
                e.args.insert("name".into(), json!(name));
                e
            })
    }

    proptest::proptest! {
        /// Any mix of events, malformed ones included, gives a trace whose
        /// tracks nest, in time order.
        #[test]
        fn arbitrary_events_give_nested_tracks(
            events in proptest::collection::vec(arbitrary_event(), 0..40),
        ) {
            let t = Decoded::of(&perfetto_trace(&events));
            let ts: Vec<u64> = t.events.iter().map(|e| e.ts).collect();
            proptest::prop_assert!(ts.windows(2).all(|w| w[0] <= w[1]));
            for d in &t.descs {
                t.slices(d.uuid);
            }
            let xs = events
                .iter()
                .filter(|e| e.ph == "X" && e.dur.is_some_and(|d| d >= 0.0) && to_ns(e.ts).is_some())
                .count();
            let on_threads: usize = t
                .descs
                .iter()
                .filter(|d| d.parent.is_some())
                .map(|d| t.events.iter().filter(|e| e.track == d.uuid && e.begin).count())
                .sum();
            // Every well-formed X is a slice (async ones come on top).
            proptest::prop_assert!(on_threads >= xs);
        }
    }

    /// Writes the sample trace to `$S2M2_PERFETTO_SAMPLE` when set, for
    /// `bench/perfetto-check/check.sh` (a decode with the official protos).
    #[test]
    fn sample_trace_writes_for_protoc() {
        let bytes = perfetto_trace(&sample());
        Decoded::of(&bytes);
        if let Ok(path) = std::env::var("S2M2_PERFETTO_SAMPLE") {
            std::fs::write(path, &bytes).unwrap();
        }
    }
}
