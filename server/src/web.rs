//! The operator web app: plain HTML, CSS and JavaScript modules from `server/web/`, embedded in
//! the binary with `include_str!`, so `nursebot serve` and a browser are all a nurse needs. `/`
//! serves the page and `/assets/{name}` its files, each with its content type, a strong ETag (a
//! hash of the bytes, answered with 304 when the browser already has it) and `Cache-Control:
//! no-cache` (revalidate every time: the URLs carry no version, and on the robot's own network a
//! 304 costs nothing). The routes need no token; the page's API calls carry it.
//!
//! The fleet (`nursebot fleet serve`, [`crate::fleet::web`]) serves the same files through the
//! same code; only its page is marked `<html data-site="fleet">` ([`fleet_index`]), from which the
//! app shows the staff's screens across robots and no nurse's screen.

use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use std::sync::OnceLock;

use crate::rest::ApiError;

/// The web routes (route templates), answered without a token.
pub const ROUTES: [&str; 2] = ["/", "/assets/{*path}"];

/// The page's Content-Security-Policy: only this server's own scripts, styles and API. Plots are
/// inlined as SVG with presentation attributes (no `style` attributes), so `style-src 'self'`
/// holds; CSV downloads are `blob:` URLs.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// One embedded file.
#[derive(Debug, Clone, Copy)]
pub struct Asset {
    /// Its name under `/assets/` (`index.html` is served at `/`).
    pub name: &'static str,
    /// Its `Content-Type`.
    pub content_type: &'static str,
    /// Its bytes.
    pub body: &'static str,
}

const HTML: &str = "text/html; charset=utf-8";
const CSS: &str = "text/css; charset=utf-8";
const JS: &str = "text/javascript; charset=utf-8";
const SVG: &str = "image/svg+xml";

/// An embedded file of `server/web/`, by its name there and its content type.
macro_rules! asset {
    ($name:literal, $content_type:expr) => {
        Asset {
            name: $name,
            content_type: $content_type,
            body: include_str!(concat!("../web/", $name)),
        }
    };
}

/// Every file of the app.
pub const ASSETS: &[Asset] = &[
    asset!("index.html", HTML),
    asset!("app.css", CSS),
    asset!("app.js", JS),
    asset!("api.js", JS),
    asset!("ui.js", JS),
    asset!("live.js", JS),
    asset!("nurse.js", JS),
    asset!("fleet.js", JS),
    asset!("staff.js", JS),
    asset!("icon.svg", SVG),
];

/// An asset by name.
pub fn asset(name: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.name == name)
}

/// The strong ETag of some bytes: the first 128 bits of their SHA-256, quoted.
pub fn etag_of(body: &[u8]) -> String {
    let digest = Sha256::digest(body);
    let hex: String = digest[..16].iter().map(|b| format!("{b:02x}")).collect();
    format!("\"{hex}\"")
}

/// The ETag of an asset, computed once.
fn etag(asset: &Asset) -> &'static str {
    static TAGS: OnceLock<Vec<String>> = OnceLock::new();
    let tags = TAGS.get_or_init(|| ASSETS.iter().map(|a| etag_of(a.body.as_bytes())).collect());
    ASSETS
        .iter()
        .position(|a| a.name == asset.name)
        .and_then(|i| tags.get(i))
        .map_or("", String::as_str)
}

/// Whether an `If-None-Match` header names this ETag (or is `*`). Weak tags compare by their
/// opaque part, as RFC 9110 says `If-None-Match` does.
pub fn matches(if_none_match: &str, etag: &str) -> bool {
    if_none_match
        .split(',')
        .map(str::trim)
        .any(|t| t == "*" || t.strip_prefix("W/").unwrap_or(t) == etag)
}

/// The `<html>` tag of the page as embedded.
const PAGE_HTML_TAG: &str = "<html lang=\"en\">";
/// The same tag on the fleet's page: the app reads `data-site` before it asks the API anything.
pub const FLEET_HTML_TAG: &str = "<html lang=\"en\" data-site=\"fleet\">";

/// The fleet's page (the robot's, its `<html>` tag marked with [`FLEET_HTML_TAG`]) and its ETag,
/// built once; `None` when the page has no tag to mark.
fn fleet_page() -> Option<&'static (String, String)> {
    static PAGE: OnceLock<Option<(String, String)>> = OnceLock::new();
    PAGE.get_or_init(|| {
        let page = asset("index.html")?.body;
        page.contains(PAGE_HTML_TAG).then(|| {
            let body = page.replacen(PAGE_HTML_TAG, FLEET_HTML_TAG, 1);
            let tag = etag_of(body.as_bytes());
            (body, tag)
        })
    })
    .as_ref()
}

/// The answer for an asset: the bytes, or 304 when the browser's copy is current.
fn serve(asset: &Asset, headers: &HeaderMap) -> Response {
    respond(asset.content_type, asset.body, etag(asset), headers)
}

/// The answer for some bytes with their type and ETag, with the app's cache and security headers.
fn respond(
    content_type: &'static str,
    body: &'static str,
    tag: &str,
    headers: &HeaderMap,
) -> Response {
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| matches(v, tag));
    let mut response = if fresh {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        (StatusCode::OK, body).into_response()
    };
    let h = response.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    if let Ok(v) = HeaderValue::from_str(tag) {
        h.insert(header::ETAG, v);
    }
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    h.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    if content_type == HTML {
        h.insert(
            header::CONTENT_SECURITY_POLICY,
            HeaderValue::from_static(CONTENT_SECURITY_POLICY),
        );
        h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    }
    response
}

/// `GET /`: the app's page.
pub async fn index(headers: HeaderMap) -> Response {
    match asset("index.html") {
        Some(a) => serve(a, &headers),
        None => ApiError::internal("the page is not embedded").into_response(),
    }
}

/// `GET /` on the fleet: the app's page, marked as the fleet's.
pub async fn fleet_index(headers: HeaderMap) -> Response {
    match fleet_page() {
        Some((body, tag)) => respond(HTML, body, tag, &headers),
        None => ApiError::internal("the fleet page has no <html> tag to mark").into_response(),
    }
}

/// `GET /assets/{name}`: one of the app's files; 404 for anything else.
pub async fn file(Path(name): Path<String>, headers: HeaderMap) -> Response {
    match asset(&name).filter(|a| a.name != "index.html") {
        Some(a) => serve(a, &headers),
        None => {
            let shown: String = name.chars().take(100).collect();
            ApiError::not_found(format!("no asset `{shown}`")).into_response()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_asset_opens_with_a_comment_saying_what_it_is_for() {
        for a in ASSETS {
            let head = a.body.trim_start();
            let ok = match a.content_type {
                HTML => head.starts_with("<!doctype html>\n<!--"),
                CSS | JS => head.starts_with("/*") || head.starts_with("//"),
                _ => head.starts_with("<!--"),
            };
            assert!(ok, "{} does not open with its comment", a.name);
        }
    }

    #[test]
    fn etags_are_strong_and_revalidate() {
        let a = asset("app.js").unwrap();
        let tag = etag(a);
        assert!(
            tag.starts_with('"') && tag.ends_with('"') && tag.len() == 34,
            "{tag}"
        );
        assert_eq!(tag, etag_of(a.body.as_bytes()));
        assert_ne!(tag, etag(asset("app.css").unwrap()));
        assert!(matches(tag, tag));
        assert!(matches(&format!("\"x\", W/{tag}"), tag));
        assert!(matches("*", tag));
        assert!(!matches("\"other\"", tag));
    }

    #[test]
    fn the_fleets_page_is_the_robots_marked_as_the_fleets() {
        let robot = asset("index.html").unwrap().body;
        let (fleet, tag) = fleet_page().expect("the fleet's page");
        assert_eq!(fleet.matches(FLEET_HTML_TAG).count(), 1);
        assert!(!robot.contains(FLEET_HTML_TAG));
        assert_eq!(fleet.replacen(FLEET_HTML_TAG, PAGE_HTML_TAG, 1), robot);
        assert_eq!(*tag, etag_of(fleet.as_bytes()));
        assert_ne!(tag, etag(asset("index.html").unwrap()));
    }

    #[test]
    fn the_page_loads_only_embedded_modules() {
        let page = asset("index.html").unwrap().body;
        for src in page.split("src=\"").skip(1) {
            let path = src.split('"').next().unwrap();
            let name = path.strip_prefix("/assets/").expect("an /assets/ path");
            assert!(asset(name).is_some(), "{path} is not embedded");
        }
        // Every module a module imports is embedded too.
        let mut imports = 0;
        for a in ASSETS.iter().filter(|a| a.content_type == JS) {
            for from in a.body.split("} from '").skip(1) {
                let path = from.split('\'').next().unwrap();
                let name = path.strip_prefix("./").expect("a relative import");
                assert!(asset(name).is_some(), "{} imports {name}", a.name);
                imports += 1;
            }
        }
        assert!(imports >= 8, "{imports} imports found");
    }
}
