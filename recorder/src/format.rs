//! The recording format: how a [`StateSample`] or [`TorqueSample`] becomes one MCAP message,
//! and back.
//!
//! * One JSON channel per service, its topic the service name (`<prefix>/labmate/state`,
//!   `<prefix>/labmate/torque`), message encoding `json`, schema encoding `jsonschema` (what
//!   Foxglove reads). Optionally a second channel per service, topic `<service>/raw`, encoding
//!   [`RAW_ENCODING`], no schema: the payload's bytes as they were in shared memory (80 or 96
//!   bytes, little-endian, `#[repr(C)]`).
//! * Every field of the payload is a JSON key of the same name. Finite floats are numbers in
//!   the shortest form that reads back to the same bits (serde_json/ryu; any correct decimal
//!   parser, Python's included, gives the same `f64`); non-finite ones are the strings `"NaN"`,
//!   `"Infinity"`, `"-Infinity"` (JSON has no such numbers). Run ids are hex strings
//!   (`"0x…"`, 64-bit values do not fit a JavaScript number); the other integers are numbers.
//! * `log_time` is the recorder's receive time, `publish_time` the sample's `send_mono_ns`,
//!   both `CLOCK_MONOTONIC` nanoseconds of the host.

use serde_json::{json, Map, Value};
use shared::contract::{StateSample, TorqueSample};

/// Version of this format (metadata key `format_version`); bump on any change of the above.
pub const FORMAT_VERSION: u32 = 1;
/// Schema name of the state channel.
pub const STATE_SCHEMA: &str = "labmate.StateSample";
/// Schema name of the torque channel.
pub const TORQUE_SCHEMA: &str = "labmate.TorqueSample";
/// Message encoding of the raw channels.
pub const RAW_ENCODING: &str = "x-labmate-raw-le";
/// Suffix of a raw channel's topic.
pub const RAW_SUFFIX: &str = "/raw";
/// Name of the metadata record.
pub const METADATA_NAME: &str = "labmate.recording";

/// A message that is not a valid sample of this format (names the field).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{schema} message: field {field}: {reason}")]
pub struct DecodeError {
    pub schema: &'static str,
    pub field: String,
    pub reason: String,
}

fn float(v: f64) -> Value {
    if v.is_finite() {
        json!(v)
    } else if v.is_nan() {
        json!("NaN")
    } else if v > 0.0 {
        json!("Infinity")
    } else {
        json!("-Infinity")
    }
}

fn floats(v: &[f64]) -> Value {
    Value::Array(v.iter().copied().map(float).collect())
}

fn run_id(v: u64) -> Value {
    json!(shared::records::RunIdHex(v).to_string())
}

/// The JSON message of a state sample.
pub fn state_json(s: &StateSample) -> Vec<u8> {
    let v = json!({
        "seq": s.seq,
        "plant_run_id": run_id(s.plant_run_id),
        "plant_time_s": float(s.plant_time_s),
        "send_mono_ns": s.send_mono_ns,
        "z": floats(&s.z),
        "flags": s.flags,
        "contract_version": s.contract_version,
    });
    serde_json::to_vec(&v).expect("a JSON value always serialises")
}

/// The JSON message of a torque sample.
pub fn torque_json(t: &TorqueSample) -> Vec<u8> {
    let v = json!({
        "answers_seq": t.answers_seq,
        "plant_run_id": run_id(t.plant_run_id),
        "controller_run_id": run_id(t.controller_run_id),
        "u": floats(&t.u),
        "gamma": float(t.gamma),
        "solve_ns": t.solve_ns,
        "step_ns": t.step_ns,
        "recv_mono_ns": t.recv_mono_ns,
        "send_mono_ns": t.send_mono_ns,
        "verdict": t.verdict,
        "flags": t.flags,
        "contract_version": t.contract_version,
        "reserved": t._reserved,
    });
    serde_json::to_vec(&v).expect("a JSON value always serialises")
}

/// The payload's bytes as in shared memory.
pub fn state_raw(s: &StateSample) -> &[u8] {
    // SAFETY: StateSample is #[repr(C)], Copy, without padding (asserted in the contract).
    unsafe { core::slice::from_raw_parts((s as *const StateSample).cast::<u8>(), core::mem::size_of::<StateSample>()) }
}

/// The payload's bytes as in shared memory.
pub fn torque_raw(t: &TorqueSample) -> &[u8] {
    // SAFETY: TorqueSample is #[repr(C)], Copy, without padding (asserted in the contract).
    unsafe { core::slice::from_raw_parts((t as *const TorqueSample).cast::<u8>(), core::mem::size_of::<TorqueSample>()) }
}

const NUM_OR_TEXT: &str = r#"{"type": ["number", "string"], "description": "non-finite values as \"NaN\", \"Infinity\", \"-Infinity\""}"#;

/// The `jsonschema` of the state channel.
pub fn state_schema() -> String {
    format!(
        r#"{{"title": "{STATE_SCHEMA}", "description": "labmate contract v{cv}: one plant measurement", "type": "object",
"properties": {{
 "seq": {{"type": "integer", "description": "plant sample index k"}},
 "plant_run_id": {{"type": "string", "description": "plant run id, hex"}},
 "plant_time_s": {NUM_OR_TEXT},
 "send_mono_ns": {{"type": "integer", "description": "CLOCK_MONOTONIC ns at publish"}},
 "z": {{"type": "array", "items": {NUM_OR_TEXT}, "minItems": 5, "maxItems": 5, "description": "[x m, y m, phi rad, v m/s, omega rad/s]"}},
 "flags": {{"type": "integer"}},
 "contract_version": {{"type": "integer"}}
}}}}"#,
        cv = shared::contract::CONTRACT_VERSION
    )
}

/// The `jsonschema` of the torque channel.
pub fn torque_schema() -> String {
    format!(
        r#"{{"title": "{TORQUE_SCHEMA}", "description": "labmate contract v{cv}: the controller's answer to one state", "type": "object",
"properties": {{
 "answers_seq": {{"type": "integer"}},
 "plant_run_id": {{"type": "string", "description": "hex"}},
 "controller_run_id": {{"type": "string", "description": "hex"}},
 "u": {{"type": "array", "items": {NUM_OR_TEXT}, "minItems": 2, "maxItems": 2, "description": "[u1, u2] N m"}},
 "gamma": {NUM_OR_TEXT},
 "solve_ns": {{"type": "integer"}},
 "step_ns": {{"type": "integer"}},
 "recv_mono_ns": {{"type": "integer"}},
 "send_mono_ns": {{"type": "integer"}},
 "verdict": {{"type": "integer"}},
 "flags": {{"type": "integer"}},
 "contract_version": {{"type": "integer"}},
 "reserved": {{"type": "integer"}}
}}}}"#,
        cv = shared::contract::CONTRACT_VERSION
    )
}

struct Fields<'a> {
    schema: &'static str,
    map: &'a Map<String, Value>,
}

impl Fields<'_> {
    fn err(&self, field: &str, reason: &str) -> DecodeError {
        DecodeError { schema: self.schema, field: field.to_string(), reason: reason.to_string() }
    }

    fn get(&self, field: &str) -> Result<&Value, DecodeError> {
        self.map.get(field).ok_or_else(|| self.err(field, "missing"))
    }

    fn u64(&self, field: &str) -> Result<u64, DecodeError> {
        self.get(field)?.as_u64().ok_or_else(|| self.err(field, "not an unsigned integer"))
    }

    fn u32(&self, field: &str) -> Result<u32, DecodeError> {
        u32::try_from(self.u64(field)?).map_err(|_| self.err(field, "above 2^32 - 1"))
    }

    fn run_id(&self, field: &str) -> Result<u64, DecodeError> {
        let text = self.get(field)?.as_str().ok_or_else(|| self.err(field, "not a string"))?;
        let hex = text.strip_prefix("0x").ok_or_else(|| self.err(field, "not 0x-prefixed hex"))?;
        u64::from_str_radix(hex, 16).map_err(|_| self.err(field, "not a 64-bit hex number"))
    }

    fn float_of(&self, field: &str, v: &Value) -> Result<f64, DecodeError> {
        match v {
            Value::Number(n) => n.as_f64().ok_or_else(|| self.err(field, "not a float")),
            Value::String(s) if s == "NaN" => Ok(f64::NAN),
            Value::String(s) if s == "Infinity" => Ok(f64::INFINITY),
            Value::String(s) if s == "-Infinity" => Ok(f64::NEG_INFINITY),
            _ => Err(self.err(field, "not a number")),
        }
    }

    fn f64(&self, field: &str) -> Result<f64, DecodeError> {
        self.float_of(field, self.get(field)?)
    }

    fn array<const N: usize>(&self, field: &str) -> Result<[f64; N], DecodeError> {
        let items = self.get(field)?.as_array().ok_or_else(|| self.err(field, "not an array"))?;
        if items.len() != N {
            return Err(self.err(field, &format!("has {} items, not {N}", items.len())));
        }
        let mut out = [0.0; N];
        for (o, v) in out.iter_mut().zip(items) {
            *o = self.float_of(field, v)?;
        }
        Ok(out)
    }
}

fn object<'a>(schema: &'static str, data: &[u8], parsed: &'a mut Value) -> Result<Fields<'a>, DecodeError> {
    *parsed = serde_json::from_slice(data).map_err(|e| DecodeError { schema, field: "(message)".into(), reason: format!("not JSON: {e}") })?;
    let map = parsed.as_object().ok_or_else(|| DecodeError { schema, field: "(message)".into(), reason: "not a JSON object".into() })?;
    Ok(Fields { schema, map })
}

/// A state sample from its JSON message.
pub fn decode_state(data: &[u8]) -> Result<StateSample, DecodeError> {
    let mut v = Value::Null;
    let f = object(STATE_SCHEMA, data, &mut v)?;
    Ok(StateSample {
        seq: f.u64("seq")?,
        plant_run_id: f.run_id("plant_run_id")?,
        plant_time_s: f.f64("plant_time_s")?,
        send_mono_ns: f.u64("send_mono_ns")?,
        z: f.array::<5>("z")?,
        flags: f.u32("flags")?,
        contract_version: f.u32("contract_version")?,
    })
}

/// A torque sample from its JSON message.
pub fn decode_torque(data: &[u8]) -> Result<TorqueSample, DecodeError> {
    let mut v = Value::Null;
    let f = object(TORQUE_SCHEMA, data, &mut v)?;
    Ok(TorqueSample {
        answers_seq: f.u64("answers_seq")?,
        plant_run_id: f.run_id("plant_run_id")?,
        controller_run_id: f.run_id("controller_run_id")?,
        u: f.array::<2>("u")?,
        gamma: f.f64("gamma")?,
        solve_ns: f.u64("solve_ns")?,
        step_ns: f.u64("step_ns")?,
        recv_mono_ns: f.u64("recv_mono_ns")?,
        send_mono_ns: f.u64("send_mono_ns")?,
        verdict: f.u32("verdict")?,
        flags: f.u32("flags")?,
        contract_version: f.u32("contract_version")?,
        _reserved: f.u32("reserved")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bits<const N: usize>(a: [f64; N]) -> [u64; N] {
        a.map(f64::to_bits)
    }

    #[test]
    fn samples_read_back_bit_for_bit() {
        // awkward values: shortest-form edge cases, subnormals, signed zero, non-finite
        let z = [0.1 + 0.2, -0.0, 5e-324, 1.7976931348623157e308, f64::NAN];
        let s = StateSample { seq: 7, plant_run_id: u64::MAX - 3, plant_time_s: 1.0 / 3.0, send_mono_ns: 123_456_789_012, z, flags: 0x14, contract_version: 1 };
        let back = decode_state(&state_json(&s)).unwrap();
        assert_eq!(bits(back.z), bits(s.z));
        assert_eq!((back.seq, back.plant_run_id, back.plant_time_s.to_bits(), back.send_mono_ns, back.flags), (7, u64::MAX - 3, s.plant_time_s.to_bits(), s.send_mono_ns, 0x14));
        let mut t = TorqueSample::answering(&s, 0x8000_0000_0000_0001, [f64::INFINITY, -2.2250738585072014e-308], 0x105);
        t.solve_ns = 9;
        let back = decode_torque(&torque_json(&t)).unwrap();
        assert_eq!(bits(back.u), bits(t.u));
        assert!(back.gamma.is_nan());
        assert_eq!((back.controller_run_id, back.verdict, back.solve_ns), (t.controller_run_id, 0x105, 9));
    }

    #[test]
    fn a_bad_field_is_named() {
        let e = decode_state(br#"{"seq": 1, "plant_run_id": "12"}"#).unwrap_err();
        assert_eq!(e.field, "plant_run_id");
        let e = decode_torque(b"[1]").unwrap_err();
        assert!(e.reason.contains("object"), "{e}");
    }

    #[test]
    fn schemas_are_json() {
        for s in [state_schema(), torque_schema()] {
            let v: Value = serde_json::from_str(&s).unwrap();
            assert_eq!(v["type"], "object");
        }
    }
}
