//! Reading requests with errors that name the field: a typed JSON body ([`Body`], through
//! `serde_path_to_error`, so that a wrong type, a missing or an unknown field names its path; the
//! CLI's JSON lines go through the same reader, [`Body::parse`]), short free text
//! ([`ShortText`]), the `{id}` path parameter, the query string ([`Query`]), and the
//! authenticated caller the role check put on the request.

use super::error::ApiError;
use crate::auth::User;
use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::Uri;
use axum::http::header::CONTENT_TYPE;
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode};

/// Longest free-text field we read (reasons, holder names), characters (ours).
pub const TEXT_MAX: usize = 500;

/// The user the role check authenticated (`rest::edge`), taken out of the request (not copied):
/// a handler has one caller.
#[derive(Debug, Clone)]
pub struct Caller(pub User);

impl<S: Send + Sync> FromRequestParts<S> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        parts
            .extensions
            .remove::<User>()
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
        use axum::extract::{Path, path::ErrorKind, rejection::PathRejection};
        // Read as an integer in place (no `String` a request); "not an integer" said as such.
        Path::<i64>::from_request_parts(parts, state)
            .await
            .map(|Path(id)| IdPath(id))
            .map_err(|e| match &e {
                PathRejection::FailedToDeserializePathParams(d)
                    if matches!(d.kind(), ErrorKind::ParseError { .. }) =>
                {
                    ApiError::invalid("id", "must be an integer id")
                }
                _ => ApiError::invalid("id", format!("bad path parameter: {e}")),
            })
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
    field_error_at(&path, message, "body")
}

/// A 400 naming the field a serde error at `path` is about (`whole` when it is about no field).
fn field_error_at(path: &str, message: String, whole: &str) -> ApiError {
    let named = ["missing field `", "unknown field `", "duplicate field `"]
        .iter()
        .find_map(|p| message.strip_prefix(p))
        .and_then(|rest| rest.split_once('`'))
        .map(|(name, _)| name.to_string());
    // An unknown key is already the last step of the path; a missing one is not.
    let field = match (path, named) {
        (".", Some(name)) => name,
        (".", None) => whole.to_string(),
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

/// Free text of at most [`TEXT_MAX`] characters (a lease holder's name, a take-over's reason):
/// longer is refused naming the field, so nothing unbounded reaches the audit log.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ShortText(String);

impl ShortText {
    /// The text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl<'de> serde::Deserialize<'de> for ShortText {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        if s.chars().count() > TEXT_MAX {
            return Err(serde::de::Error::custom(format!(
                "must be at most {TEXT_MAX} characters"
            )));
        }
        Ok(Self(s))
    }
}

impl utoipa::PartialSchema for ShortText {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .max_length(Some(TEXT_MAX))
            .into()
    }
}
impl utoipa::ToSchema for ShortText {}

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

/// A query string read into `T` (`deny_unknown_fields`; every field read from text by the
/// helpers below), refusing an unknown or repeated parameter and a bad value naming it. Not
/// `axum::extract::Query` itself: its rejection says what serde said, without the parameter.
#[derive(Debug, Clone)]
pub struct Query<T>(pub T);

impl<T: serde::de::DeserializeOwned> Query<T> {
    /// Parses a raw query string (without the `?`).
    pub fn parse(query: &str) -> Result<Self, ApiError> {
        let uri: Uri = format!("/?{query}")
            .parse()
            .map_err(|_| ApiError::invalid("query", "not a query string"))?;
        Self::from_uri(&uri)
    }

    /// Parses a URI's query string.
    pub fn from_uri(uri: &Uri) -> Result<Self, ApiError> {
        let axum::extract::Query(pairs) =
            axum::extract::Query::<Vec<(String, String)>>::try_from_uri(uri)
                .map_err(|e| ApiError::invalid("query", format!("bad query string: {e}")))?;
        let de =
            serde::de::value::MapDeserializer::<_, serde::de::value::Error>::new(pairs.into_iter());
        serde_path_to_error::deserialize(de).map(Self).map_err(|e| {
            let path = e.path().to_string();
            field_error_at(&path, e.into_inner().to_string(), "query")
        })
    }
}

impl<S: Send + Sync, T: serde::de::DeserializeOwned> FromRequestParts<S> for Query<T> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, ApiError> {
        Self::from_uri(&parts.uri)
    }
}

/// A query parameter's text, trimmed; an empty one counts as absent (`?since=`).
pub fn text<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: std::str::FromStr,
    T::Err: std::fmt::Display,
{
    let raw = <std::borrow::Cow<'de, str> as serde::Deserialize>::deserialize(d)?;
    match raw.trim() {
        "" => Ok(None),
        t => t.parse().map(Some).map_err(serde::de::Error::custom),
    }
}

/// An integer query parameter (present and empty is refused, as the OpenAPI document says).
pub fn integer<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
    let raw = <std::borrow::Cow<'de, str> as serde::Deserialize>::deserialize(d)?;
    raw.trim()
        .parse()
        .map(Some)
        .map_err(|_| serde::de::Error::custom("must be an integer"))
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Lease {
        #[serde(default)]
        holder: Option<ShortText>,
    }

    #[test]
    fn short_text_over_its_limit_is_refused_naming_the_field() {
        let ok = format!(r#"{{"holder": "{}"}}"#, "é".repeat(TEXT_MAX));
        let holder = Body::<Lease>::parse(ok.as_bytes())
            .unwrap()
            .0
            .holder
            .unwrap();
        assert_eq!(holder.as_str().chars().count(), TEXT_MAX);
        let long = format!(r#"{{"holder": "{}"}}"#, "x".repeat(TEXT_MAX + 1));
        let e = Body::<Lease>::parse(long.as_bytes()).unwrap_err();
        assert_eq!(e.field(), Some("holder"));
        assert!(e.message().contains("at most 500 characters"), "{e}");
        assert!(Body::<Lease>::parse(b"").unwrap().0.holder.is_none());
        assert!(
            Body::<Lease>::parse(br#"{"holder": null}"#)
                .unwrap()
                .0
                .holder
                .is_none()
        );
    }

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Filters {
        #[serde(default, deserialize_with = "integer")]
        patient_id: Option<i64>,
        #[serde(default, deserialize_with = "text")]
        since: Option<String>,
    }

    #[test]
    fn query_parameters_are_checked() {
        let q = |s: &str| Query::<Filters>::parse(s).map(|q| q.0);
        let f = q("patient_id=3&since=").unwrap();
        assert_eq!((f.patient_id, f.since), (Some(3), None));
        let field = |s: &str| q(s).unwrap_err().field().map(str::to_string);
        assert_eq!(field("patient=3").as_deref(), Some("patient"));
        assert_eq!(field("patient_id=ten").as_deref(), Some("patient_id"));
        assert_eq!(field("patient_id=").as_deref(), Some("patient_id"));
        assert_eq!(field("since=a&since=b").as_deref(), Some("since"));
        assert!(q("").unwrap().patient_id.is_none());
    }
}
