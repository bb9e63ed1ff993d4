//! Reading requests with errors that name the field: the JSON body (read as a
//! `serde_json::Value`, then field by field, since serde's own type errors do not say which key),
//! the `{id}` path parameter, the query string, and the authenticated caller the role check put
//! on the request.

use super::error::ApiError;
use crate::auth::User;
use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::Uri;
use axum::http::header::CONTENT_TYPE;
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode};
use serde_json::{Map, Value};
use std::collections::BTreeMap;

/// Longest free-text field we read (reasons, holder names), characters (ours).
pub const TEXT_MAX: usize = 500;

/// The user the role check authenticated (see `rest::authorize`).
#[derive(Debug, Clone)]
pub struct Caller(pub User);

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        parts
            .extensions
            .get::<User>()
            .cloned()
            .map(Caller)
            .ok_or_else(|| {
                ApiError::internal(format!(
                    "{} {} reached a handler without the role check",
                    parts.method,
                    parts.uri.path()
                ))
            })
    }
}

/// The `{id}` of a path such as `/api/v1/patients/{id}`.
#[derive(Debug, Clone, Copy)]
pub struct IdPath(pub i64);

impl<S: Send + Sync> FromRequestParts<S> for IdPath {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, ApiError> {
        let axum::extract::Path(raw) =
            axum::extract::Path::<String>::from_request_parts(parts, state)
                .await
                .map_err(|e| ApiError::invalid("id", format!("bad path parameter: {e}")))?;
        raw.parse::<i64>()
            .map(IdPath)
            .map_err(|_| ApiError::invalid("id", "must be an integer id"))
    }
}

/// Whether a `Content-Type` is JSON (`application/json`, `application/*+json`).
fn is_json(headers: &HeaderMap) -> bool {
    match headers.get(CONTENT_TYPE) {
        None => true,
        Some(v) => v
            .to_str()
            .ok()
            .and_then(|s| s.split(';').next())
            .map(|m| m.trim().to_ascii_lowercase())
            .is_some_and(|m| m == "application/json" || m.ends_with("+json")),
    }
}

/// A JSON object body. An empty body reads as `{}`; a missing `Content-Type` is taken as JSON.
#[derive(Debug, Clone, Default)]
pub struct JsonBody(pub Value);

impl JsonBody {
    /// Parses bytes as a JSON object.
    pub fn parse(bytes: &[u8]) -> Result<Self, ApiError> {
        if bytes.iter().all(u8::is_ascii_whitespace) {
            return Ok(Self(Value::Object(Map::new())));
        }
        let value: Value = serde_json::from_slice(bytes)
            .map_err(|e| ApiError::malformed(format!("the body is not valid JSON: {e}")))?;
        if !value.is_object() {
            return Err(ApiError::invalid(
                "body",
                format!("must be a JSON object, got {}", kind(&value)),
            ));
        }
        Ok(Self(value))
    }

    /// The body's fields, refusing any key not in `known`.
    pub fn fields(&self, known: &[&str]) -> Result<Fields<'_>, ApiError> {
        Fields::object(&self.0, "", known)
    }
}

impl<S: Send + Sync> FromRequest<S> for JsonBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        if !is_json(req.headers()) {
            return Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "send the body as JSON (Content-Type: application/json)",
            ));
        }
        let bytes = Bytes::from_request(req, state).await.map_err(|e| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::new(
                    StatusCode::PAYLOAD_TOO_LARGE,
                    "payload_too_large",
                    "the body is too large",
                )
            } else {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "malformed_json",
                    format!("the body could not be read: {}", e.body_text()),
                )
            }
        })?;
        Self::parse(&bytes)
    }
}

/// What kind of JSON value this is, in words.
pub fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

/// The fields of one JSON object, with the path that leads to it (`""` or `"from."`).
#[derive(Debug)]
pub struct Fields<'a> {
    map: &'a Map<String, Value>,
    path: String,
}

impl<'a> Fields<'a> {
    /// The value must be an object whose keys are all in `known`.
    pub fn object(value: &'a Value, path: &str, known: &[&str]) -> Result<Self, ApiError> {
        let name = if path.is_empty() {
            "body".to_string()
        } else {
            path.trim_end_matches('.').to_string()
        };
        let Value::Object(map) = value else {
            return Err(ApiError::invalid(
                name,
                format!("must be a JSON object, got {}", kind(value)),
            ));
        };
        if let Some(unknown) = map.keys().find(|k| !known.contains(&k.as_str())) {
            return Err(ApiError::invalid(
                format!("{path}{unknown}"),
                format!("unknown field; expected one of: {}", known.join(", ")),
            ));
        }
        Ok(Self {
            map,
            path: path.to_string(),
        })
    }

    /// The full name of a key (`from.kind`).
    pub fn name(&self, key: &str) -> String {
        format!("{}{key}", self.path)
    }

    /// A key's value; `null` counts as absent.
    fn get(&self, key: &str) -> Option<&'a Value> {
        self.map.get(key).filter(|v| !v.is_null())
    }

    fn missing(&self, key: &str, what: &str) -> ApiError {
        ApiError::invalid(self.name(key), format!("is required ({what})"))
    }

    fn wrong(&self, key: &str, what: &str, v: &Value) -> ApiError {
        ApiError::invalid(self.name(key), format!("must be {what}, got {}", kind(v)))
    }

    /// A required string.
    pub fn string(&self, key: &str) -> Result<&'a str, ApiError> {
        self.opt_string(key)?
            .ok_or_else(|| self.missing(key, "a string"))
    }

    /// An optional string.
    pub fn opt_string(&self, key: &str) -> Result<Option<&'a str>, ApiError> {
        match self.get(key) {
            None => Ok(None),
            Some(Value::String(s)) => Ok(Some(s.as_str())),
            Some(v) => Err(self.wrong(key, "a string", v)),
        }
    }

    /// An optional free-text string of at most [`TEXT_MAX`] characters (empty when absent).
    pub fn text(&self, key: &str) -> Result<&'a str, ApiError> {
        let s = self.opt_string(key)?.unwrap_or("");
        if s.chars().count() > TEXT_MAX {
            return Err(ApiError::invalid(
                self.name(key),
                format!("must be at most {TEXT_MAX} characters"),
            ));
        }
        Ok(s)
    }

    /// A required number.
    pub fn number(&self, key: &str) -> Result<f64, ApiError> {
        self.opt_number(key)?
            .ok_or_else(|| self.missing(key, "a number"))
    }

    /// An optional number.
    pub fn opt_number(&self, key: &str) -> Result<Option<f64>, ApiError> {
        match self.get(key) {
            None => Ok(None),
            Some(v) => v
                .as_f64()
                .filter(|x| x.is_finite())
                .map(Some)
                .ok_or_else(|| self.wrong(key, "a number", v)),
        }
    }

    /// A required integer.
    pub fn integer(&self, key: &str) -> Result<i64, ApiError> {
        self.opt_integer(key)?
            .ok_or_else(|| self.missing(key, "an integer"))
    }

    /// An optional integer.
    pub fn opt_integer(&self, key: &str) -> Result<Option<i64>, ApiError> {
        match self.get(key) {
            None => Ok(None),
            Some(v) => v
                .as_i64()
                .map(Some)
                .ok_or_else(|| self.wrong(key, "an integer", v)),
        }
    }

    /// An optional boolean (false when absent).
    pub fn flag(&self, key: &str) -> Result<bool, ApiError> {
        match self.get(key) {
            None => Ok(false),
            Some(Value::Bool(b)) => Ok(*b),
            Some(v) => Err(self.wrong(key, "true or false", v)),
        }
    }

    /// A required nested object whose keys are all in `known`.
    pub fn object_field(&self, key: &str, known: &[&str]) -> Result<Fields<'a>, ApiError> {
        match self.get(key) {
            None => Err(self.missing(key, "an object")),
            Some(v) => Fields::object(v, &format!("{}.", self.name(key)), known),
        }
    }
}

/// A query string's parameters. An empty text value (`?since=`) counts as absent; an empty
/// integer (`?patient_id=`) is no integer and is refused, as the OpenAPI document says.
#[derive(Debug, Default)]
pub struct QueryParams(BTreeMap<String, String>);

impl QueryParams {
    /// Parses a URI's query, refusing any parameter not in `known` and repeated ones.
    pub fn parse(uri: &Uri, known: &[&str]) -> Result<Self, ApiError> {
        let axum::extract::Query(pairs) =
            axum::extract::Query::<Vec<(String, String)>>::try_from_uri(uri)
                .map_err(|e| ApiError::invalid("query", format!("bad query string: {e}")))?;
        let mut map = BTreeMap::new();
        for (k, v) in pairs {
            if !known.contains(&k.as_str()) {
                return Err(ApiError::invalid(
                    k,
                    format!(
                        "unknown query parameter; expected one of: {}",
                        known.join(", ")
                    ),
                ));
            }
            if map.insert(k.clone(), v.trim().to_string()).is_some() {
                return Err(ApiError::invalid(k, "given more than once"));
            }
        }
        Ok(Self(map))
    }

    /// A parameter's text; an empty one counts as absent.
    pub fn string(&self, key: &str) -> Option<&str> {
        self.0
            .get(key)
            .map(String::as_str)
            .filter(|v| !v.is_empty())
    }

    /// An integer parameter (present and empty is refused).
    pub fn integer(&self, key: &str) -> Result<Option<i64>, ApiError> {
        self.0
            .get(key)
            .map(|v| {
                v.parse::<i64>()
                    .map_err(|_| ApiError::invalid(key, "must be an integer"))
            })
            .transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn bodies_must_be_json_objects() {
        assert!(JsonBody::parse(b"").unwrap().0.is_object());
        let e = JsonBody::parse(b"{\"a\": ").unwrap_err();
        assert_eq!((e.status().as_u16(), e.code()), (400, "malformed_json"));
        let e = JsonBody::parse(b"[1]").unwrap_err();
        assert_eq!(e.field(), Some("body"));
    }

    #[test]
    fn field_errors_name_the_field() {
        let v = json!({"height_mm": "tall", "from": {"kind": 3}, "n": 2.5, "none": null});
        let f = Fields::object(&v, "", &["height_mm", "from", "n", "none", "w"]).unwrap();
        let e = f.number("height_mm").unwrap_err();
        assert_eq!(e.field(), Some("height_mm"));
        assert!(
            e.to_string().contains("must be a number, got a string"),
            "{e}"
        );
        assert_eq!(f.number("w").unwrap_err().field(), Some("w"));
        assert_eq!(f.opt_number("none").unwrap(), None);
        assert_eq!(f.integer("n").unwrap_err().field(), Some("n"));
        let from = f.object_field("from", &["kind"]).unwrap();
        assert_eq!(from.string("kind").unwrap_err().field(), Some("from.kind"));
        let e = Fields::object(&v, "", &["height_mm"]).unwrap_err();
        assert!(e.field().is_some_and(|f| f != "height_mm"), "{e}");
        let e = f.object_field("from", &[]).unwrap_err();
        assert_eq!(e.field(), Some("from.kind"));
    }

    #[test]
    fn query_parameters_are_checked() {
        let uri = |q: &str| format!("/x?{q}").parse::<Uri>().unwrap();
        let q = QueryParams::parse(&uri("patient_id=3&since="), &["patient_id", "since"]).unwrap();
        assert_eq!(q.integer("patient_id").unwrap(), Some(3));
        assert_eq!(q.string("since"), None);
        let e = QueryParams::parse(&uri("patient=3"), &["patient_id"]).unwrap_err();
        assert_eq!(e.field(), Some("patient"));
        let q = QueryParams::parse(&uri("limit=ten"), &["limit"]).unwrap();
        assert_eq!(q.integer("limit").unwrap_err().field(), Some("limit"));
        assert!(QueryParams::parse(&uri("limit=1&limit=2"), &["limit"]).is_err());
    }
}
