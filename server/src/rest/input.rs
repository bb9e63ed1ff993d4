//! Reading requests with errors that name the field: a typed JSON body ([`Body`], through
//! `serde_path_to_error`, so that a wrong type, a missing or an unknown field names its path), the
//! robot commands' bodies still read field by field ([`JsonBody`]), the `{id}` path parameter,
//! the query string, and the authenticated caller the role check put on the request.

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
        Self::parse(&body_bytes(req, state).await?)
    }
}

/// A JSON object body read into `T` (`deny_unknown_fields`): an empty body reads as `{}`; a
/// body that is not JSON is `malformed_json`; anything else wrong is a 400 naming the field.
#[derive(Debug, Clone)]
pub struct Body<T>(pub T);

impl<T: serde::de::DeserializeOwned> Body<T> {
    /// Parses bytes as `T`.
    pub fn parse(bytes: &[u8]) -> Result<Self, ApiError> {
        let bytes: &[u8] = if bytes.iter().all(u8::is_ascii_whitespace) {
            b"{}"
        } else {
            bytes
        };
        if bytes.iter().find(|b| !b.is_ascii_whitespace()) != Some(&b'{') {
            // serde would read a struct from an array too; the contract is an object.
            return Err(
                match serde_json::from_slice::<serde::de::IgnoredAny>(bytes) {
                    Err(e) => ApiError::malformed(format!("the body is not valid JSON: {e}")),
                    Ok(_) => ApiError::invalid("body", "must be a JSON object"),
                },
            );
        }
        let mut de = serde_json::Deserializer::from_slice(bytes);
        let value = serde_path_to_error::deserialize(&mut de).map_err(field_error)?;
        de.end()
            .map_err(|e| ApiError::malformed(format!("the body is not valid JSON: {e}")))?;
        Ok(Self(value))
    }
}

/// The field a serde error is about: its path, and for a missing or unknown field the field's
/// own name (serde reports those at the object that lacks or has it).
fn field_error(e: serde_path_to_error::Error<serde_json::Error>) -> ApiError {
    use serde_json::error::Category;
    let path = e.path().to_string();
    let inner = e.into_inner();
    if !matches!(inner.classify(), Category::Data) {
        return ApiError::malformed(format!("the body is not valid JSON: {inner}"));
    }
    let message = inner.to_string();
    // serde_json appends " at line L column C"; the field says where.
    let message = message
        .rsplit_once(" at line ")
        .map_or(message.as_str(), |(m, _)| m)
        .to_string();
    let named = ["missing field `", "unknown field `"]
        .iter()
        .find_map(|p| message.strip_prefix(p))
        .and_then(|rest| rest.split_once('`'))
        .map(|(name, _)| name.to_string());
    // An unknown key is already the last step of the path; a missing one is not.
    let field = match (path.as_str(), named) {
        (".", Some(name)) => name,
        (".", None) => "body".to_string(),
        (p, Some(name)) if p != name && !p.ends_with(&format!(".{name}")) => {
            format!("{p}.{name}")
        }
        (p, _) => p.to_string(),
    };
    ApiError::invalid(field, message)
}

impl<S: Send + Sync, T: serde::de::DeserializeOwned> FromRequest<S> for Body<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        Self::parse(&body_bytes(req, state).await?)
    }
}

/// A request's body bytes, refused unless JSON and within the size limit.
async fn body_bytes<S: Send + Sync>(req: Request, state: &S) -> Result<Bytes, ApiError> {
    if !is_json(req.headers()) {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "send the body as JSON (Content-Type: application/json)",
        ));
    }
    Bytes::from_request(req, state).await.map_err(|e| {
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
    })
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

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)] // Read only for its errors.
    struct Inner {
        kind: String,
    }

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)] // Read only for its errors.
    struct Outer {
        height_mm: f64,
        from: Inner,
        note: Option<String>,
    }

    #[test]
    fn typed_bodies_name_the_field_at_fault() {
        let field = |body: &str| {
            let e = Body::<Outer>::parse(body.as_bytes()).unwrap_err();
            (e.code(), e.field().unwrap_or_default().to_string())
        };
        let ok = r#"{"height_mm": 1650, "from": {"kind": "bed"}, "note": null}"#;
        assert_eq!(
            Body::<Outer>::parse(ok.as_bytes()).unwrap().0.height_mm,
            1650.0
        );
        let bad =
            |b: &str, f: &str| assert_eq!(field(b), ("invalid_argument", f.to_string()), "{b}");
        bad(
            r#"{"height_mm": "tall", "from": {"kind": "bed"}}"#,
            "height_mm",
        );
        bad(r#"{"from": {"kind": "bed"}}"#, "height_mm");
        bad(
            r#"{"height_mm": 1, "from": {"kind": "bed"}, "name": "J"}"#,
            "name",
        );
        bad(r#"{"height_mm": 1, "from": {"kind": 3}}"#, "from.kind");
        bad(r#"{"height_mm": 1, "from": {}}"#, "from.kind");
        bad(
            r#"{"height_mm": 1, "from": {"kind": "bed", "x": 1}}"#,
            "from.x",
        );
        bad("[1, 2]", "body");
        bad("", "height_mm");
        assert_eq!(field("[1").0, "malformed_json");
        assert_eq!(field(r#"{"height_mm": "#).0, "malformed_json");
        assert_eq!(
            field(r#"{"height_mm": 1, "from": {"kind": "b"}} x"#).0,
            "malformed_json"
        );
    }

    #[test]
    fn field_errors_name_the_field() {
        let v = json!({"height_mm": "tall", "from": {"kind": 3}, "n": 2.5, "none": null});
        let f = Fields::object(&v, "", &["height_mm", "from", "n", "none", "w"]).unwrap();
        let e = f.opt_number("height_mm").unwrap_err();
        assert_eq!(e.field(), Some("height_mm"));
        assert!(
            e.to_string().contains("must be a number, got a string"),
            "{e}"
        );
        assert_eq!(f.string("w").unwrap_err().field(), Some("w"));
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
