//! `GET /api/v1/openapi.json`: an OpenAPI 3.1 description of the API whose schemas are generated
//! from the request and response types themselves. Each such type is declared through
//! `api_type!`, which emits the struct unchanged and a [`Schema`] impl from the same field list
//! (names after serde renames, types, and whether serde lets the field be left out), so the
//! document cannot drift from what the handlers parse and send. The operation table at the end
//! is checked against the router by `tests/daemon.rs`.

use serde_json::{json, Map, Value};

/// A type's JSON Schema.
pub trait Schema {
    fn schema() -> Value;
    /// Whether a field of this type must be present (an `Option` need not).
    const REQUIRED: bool = true;
}

impl Schema for f64 {
    fn schema() -> Value {
        json!({"type": "number"})
    }
}
impl Schema for bool {
    fn schema() -> Value {
        json!({"type": "boolean"})
    }
}
impl Schema for String {
    fn schema() -> Value {
        json!({"type": "string"})
    }
}
impl Schema for std::borrow::Cow<'static, str> {
    fn schema() -> Value {
        String::schema()
    }
}
impl Schema for u32 {
    fn schema() -> Value {
        json!({"type": "integer", "minimum": 0})
    }
}
impl Schema for u64 {
    fn schema() -> Value {
        json!({"type": "integer", "minimum": 0})
    }
}
impl Schema for i32 {
    fn schema() -> Value {
        json!({"type": "integer"})
    }
}
impl<const N: usize> Schema for [f64; N] {
    fn schema() -> Value {
        json!({"type": "array", "items": {"type": "number"}, "minItems": N, "maxItems": N})
    }
}
impl<T: Schema> Schema for Vec<T> {
    fn schema() -> Value {
        json!({"type": "array", "items": T::schema()})
    }
}
impl<T: Schema> Schema for Option<T> {
    fn schema() -> Value {
        json!({"anyOf": [T::schema(), {"type": "null"}]})
    }
    const REQUIRED: bool = false;
}

/// The JSON name and optionality of a field from its serde attributes' text.
/// Only what is inside `serde(…)` counts (doc comments arrive in the same text).
pub fn field(name: &str, attrs: &str, type_required: bool) -> (String, bool) {
    let serde: Vec<&str> = attrs
        .split("serde")
        .skip(1)
        .filter_map(|rest| rest.trim_start().strip_prefix('(')?.split(')').next())
        .collect();
    let renamed = serde.iter().find_map(|s| {
        let after = s.split("rename").nth(1)?;
        after.trim_start().strip_prefix('=')?.split('"').nth(1)
    });
    let defaulted = serde
        .iter()
        .any(|s| s.split(',').any(|p| p.trim().starts_with("default")));
    (
        renamed.map_or_else(|| name.to_string(), str::to_string),
        type_required && !defaulted,
    )
}

/// Declares a struct and derives its [`Schema`] from the same tokens.
#[macro_export]
macro_rules! api_type {
    (
        $(#[$m:meta])*
        $vis:vis struct $name:ident {
            $( $(#[$fm:meta])* $fvis:vis $f:ident : $t:ty ),* $(,)?
        }
    ) => {
        $(#[$m])*
        $vis struct $name {
            $( $(#[$fm])* $fvis $f : $t ),*
        }
        impl $crate::openapi::Schema for $name {
            fn schema() -> serde_json::Value {
                #[allow(unused_mut)]
                let mut props = serde_json::Map::new();
                #[allow(unused_mut)]
                let mut required: Vec<serde_json::Value> = Vec::new();
                $(
                    let (n, req) = $crate::openapi::field(
                        stringify!($f),
                        stringify!($($fm)*),
                        <$t as $crate::openapi::Schema>::REQUIRED,
                    );
                    props.insert(n.clone(), <$t as $crate::openapi::Schema>::schema());
                    if req {
                        required.push(serde_json::Value::String(n));
                    }
                )*
                let deny = stringify!($($m)*).contains("deny_unknown_fields");
                serde_json::json!({
                    "type": "object",
                    "properties": props,
                    "required": required,
                    "additionalProperties": !deny,
                })
            }
        }
    };
}

/// What a successful call returns.
pub enum Reply {
    /// This status with a JSON body of this schema.
    Json(u16, fn() -> Value),
    /// 200 with a body of this media type (a string).
    Text(&'static str),
    /// This status and no body.
    Empty(u16),
}

/// One operation: method, path, summary, request body schema, success reply, the error codes
/// its handler returns (those every request can meet are added by [`document`]).
pub struct Operation {
    pub method: &'static str,
    pub path: &'static str,
    pub summary: &'static str,
    pub request: Option<fn() -> Value>,
    pub reply: Reply,
    pub errors: &'static [u16],
}

fn error_text(code: u16) -> &'static str {
    match code {
        400 => "malformed: the body is not JSON, or a path parameter does not parse",
        401 => "a valid bearer token is required",
        403 => "the request's Origin is not the daemon's own page nor an allowed origin",
        404 => "unknown vehicle, obstacle or target",
        409 => "not allowed in the current state (wrong_state, no_link, no_mocap, target_not_tracked), or refused by the vehicle",
        413 => "the body is larger than 16 KiB",
        415 => "the body must be Content-Type: application/json",
        421 => "the Host header is not a name of this daemon (DNS rebinding guard)",
        422 => "invalid: unknown fields, wrong types or out-of-range values; unknown_target names the bodies the mocap knows",
        503 => "the daemon's own passing state, with Retry-After: the vehicle's pose not settled yet (settling), or at its connection or event-stream limit",
        504 => "the vehicle did not answer",
        _ => "error",
    }
}

/// The error codes of an operation: its own, those of every request (Origin, Host, the
/// connection limit), those of every request with a body, and 401 only where a token applies.
fn error_codes(op: &Operation, token_required: bool) -> Vec<u16> {
    let mutating = op.method != "get";
    let mut codes: Vec<u16> = op.errors.to_vec();
    codes.extend([403, 421, 503]);
    if op.method == "post" {
        codes.extend([400, 413, 415]);
    }
    if mutating && token_required {
        codes.push(401);
    } else {
        codes.retain(|&c| c != 401);
    }
    codes.sort_unstable();
    codes.dedup();
    codes
}

fn path_parameter(name: &str) -> Value {
    let schema = match name {
        "id" => json!({"type": "integer", "minimum": 0, "maximum": u32::MAX}),
        _ => json!({"type": "string"}),
    };
    json!({"name": name, "in": "path", "required": true, "schema": schema})
}

/// The whole document. `token_required`: the daemon has a bearer token, so mutating operations
/// need it (and may answer 401); without one they have no security requirement.
pub fn document(ops: &[Operation], error_schema: Value, token_required: bool) -> Value {
    let mut paths = Map::new();
    for op in ops {
        let mut responses = Map::new();
        let (status, ok) = match &op.reply {
            Reply::Json(status, schema) => (
                *status,
                json!({"description": "ok", "content": {"application/json": {"schema": schema()}}}),
            ),
            Reply::Text(media) => (
                200,
                json!({"description": "ok", "content": {*media: {"schema": {"type": "string"}}}}),
            ),
            Reply::Empty(status) => (*status, json!({"description": "done, no body"})),
        };
        responses.insert(status.to_string(), ok);
        for c in error_codes(op, token_required) {
            let mut r = json!({"description": error_text(c), "content": {"application/json": {"schema": error_schema.clone()}}});
            if c == 503 {
                r["headers"] = json!({"Retry-After": {
                    "description": "seconds until the passing state is expected to be over",
                    "required": true,
                    "schema": {"type": "integer", "minimum": 1},
                }});
            }
            responses.insert(c.to_string(), r);
        }
        let mut o = json!({"summary": op.summary, "responses": responses});
        if let Some(req) = op.request {
            let schema = req();
            // A body with nothing to say (`{}`) may be left out.
            let optional = schema["properties"]
                .as_object()
                .is_some_and(serde_json::Map::is_empty);
            o["requestBody"] =
                json!({"required": !optional, "content": {"application/json": {"schema": schema}}});
        }
        let params: Vec<Value> = op
            .path
            .split('/')
            .filter_map(|seg| seg.strip_prefix('{').and_then(|s| s.strip_suffix('}')))
            .map(path_parameter)
            .collect();
        if !params.is_empty() {
            o["parameters"] = Value::Array(params);
        }
        if token_required && op.method != "get" {
            o["security"] = json!([{"bearer": []}]);
        }
        let entry = paths
            .entry(format!("/api/v1{}", op.path))
            .or_insert_with(|| json!({}));
        entry[op.method] = o;
    }
    let mut doc = json!({
        "openapi": "3.1.0",
        "info": {
            "title": "fieldpilot",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "Ground-station daemon: mocap in, ePFC, MAVLink out. Requests that change something are JSON (Content-Type: application/json; an empty body or {} where there is nothing to say) and need the bearer token when one is configured; requests from another web origin or with a foreign Host name are refused.",
        },
        "paths": paths,
    });
    if token_required {
        doc["components"] =
            json!({"securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}});
    }
    doc
}

/// Sets `minimum`/`maximum` (or the exclusive forms) of a property of an object schema.
pub fn bound(
    schema: &mut Value,
    property: &str,
    min: Option<f64>,
    max: Option<f64>,
    exclusive_min: bool,
) {
    let p = &mut schema["properties"][property];
    if let Some(m) = min {
        p[if exclusive_min {
            "exclusiveMinimum"
        } else {
            "minimum"
        }] = json!(m);
    }
    if let Some(m) = max {
        p["maximum"] = json!(m);
    }
}

/// Bounds every number of a `[f64; 3]` property to ±`limit`.
pub fn bound_items(schema: &mut Value, property: &str, limit: f64) {
    schema["properties"][property]["items"] =
        json!({"type": "number", "minimum": -limit, "maximum": limit});
}

#[cfg(test)]
mod tests {
    use super::*;

    crate::api_type! {
        #[derive(serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Probe {
            /// A doc comment that says default and rename = "x" changes nothing.
            a: f64,
            #[serde(default)]
            b: bool,
            #[serde(default, rename = "loop")]
            looping: bool,
            c: Option<[f64; 3]>,
        }
    }

    #[test]
    fn the_schema_follows_the_declaration() {
        let s = Probe::schema();
        assert_eq!(s["required"], json!(["a"]));
        assert_eq!(s["additionalProperties"], false);
        assert_eq!(s["properties"]["loop"]["type"], "boolean");
        assert_eq!(s["properties"]["c"]["anyOf"][0]["minItems"], 3);
        // And serde agrees: `loop` is the field's name, the defaulted ones may be left out.
        let p: Probe = serde_json::from_str(r#"{"a": 1, "loop": true}"#).unwrap();
        assert!(p.looping && !p.b && p.c.is_none() && p.a == 1.0);
    }
}
