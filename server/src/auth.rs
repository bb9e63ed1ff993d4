//! Bearer tokens with roles: generated at random, shown once, stored only as SHA-256 hashes. The
//! same check serves REST (`Authorization` header) and gRPC (`authorization` metadata). Repeated
//! wrong tokens from one peer lock that peer's wrong tokens out for a while (and are logged); a
//! valid token always gets in, so nobody's guesses can block an emergency stop. Tokens never
//! appear in logs: only a user's id, name and role do.

use crate::db::{Db, DbError};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

/// Failed attempts one peer may make within [`FAILURE_WINDOW`] before it is refused (ours).
pub const MAX_FAILURES: u32 = 10;
/// The window over which failures count (ours).
pub const FAILURE_WINDOW: Duration = Duration::from_secs(60);
/// Random bytes in a token (ours: 256 bits).
const TOKEN_BYTES: usize = 32;
/// How long a checked token is trusted without asking the database again (ours): a token revoked
/// with `nursebot token revoke` stops working within this time.
pub const CACHE_TTL: Duration = Duration::from_secs(2);

/// Every token starts with this, so a leaked one is easy to recognise and scan for.
pub const TOKEN_PREFIX: &str = "nbt_";

/// What a user may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// Starts and supervises transfers; stores patients; submits surveys.
    Nurse,
    /// Reviews transfers and surveys.
    Reviewer,
    /// Scripts test runs: simulation, telemetry, commands.
    Engineer,
    /// Everything, and tokens.
    Admin,
}

impl Role {
    /// All roles.
    pub const ALL: [Role; 4] = [Self::Nurse, Self::Reviewer, Self::Engineer, Self::Admin];

    /// The role's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Nurse => "nurse",
            Self::Reviewer => "reviewer",
            Self::Engineer => "engineer",
            Self::Admin => "admin",
        }
    }

    /// Parses a role's name.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.name() == name)
    }
}

/// What a caller asks to do: the one permission table, keyed by this, that both doors (REST's
/// route table and gRPC's method table name an operation for each route and method), the core
/// (the lease) and the generated role table in docs/SECURITY.md all read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Operation {
    /// Stop every axis: anyone who can see the robot.
    EmergencyStop,
    /// Take the lease, send the heartbeat, start and command transfers, release the stop.
    Control,
    /// The robot's state, its event stream, its limits, who the caller is.
    Observe,
    /// Kinematics and plans that move nothing.
    Kinematics,
    /// Live telemetry of the robot in motion.
    LiveTelemetry,
    /// Stored telemetry (it names no patient).
    StoredTelemetry,
    /// The simulated backend's speed and faults.
    Simulate,
    /// Patients, transfers, surveys and the comfort report.
    ReadRecords,
    /// Storing and changing patients.
    WritePatients,
    /// Submitting a comfort survey.
    SubmitSurvey,
}

impl Operation {
    /// Every operation.
    pub const ALL: [Operation; 10] = [
        Self::EmergencyStop,
        Self::Control,
        Self::Observe,
        Self::Kinematics,
        Self::LiveTelemetry,
        Self::StoredTelemetry,
        Self::Simulate,
        Self::ReadRecords,
        Self::WritePatients,
        Self::SubmitSurvey,
    ];

    /// The roles that may do it: the permission table.
    pub fn roles(self) -> &'static [Role] {
        use Role::{Admin, Engineer, Nurse, Reviewer};
        match self {
            Self::EmergencyStop | Self::Observe | Self::Kinematics | Self::StoredTelemetry => {
                &Role::ALL
            }
            Self::Control | Self::LiveTelemetry => &[Nurse, Engineer, Admin],
            Self::Simulate => &[Engineer, Admin],
            Self::ReadRecords => &[Nurse, Reviewer, Admin],
            Self::WritePatients => &[Nurse, Admin],
            Self::SubmitSurvey => &[Nurse],
        }
    }
}

/// An authenticated user.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct User {
    /// Id.
    pub id: i64,
    /// Name.
    pub name: String,
    /// Role.
    pub role: Role,
}

impl User {
    /// Refused unless the user's role may do `operation`.
    pub fn may(&self, operation: Operation) -> Result<(), AuthError> {
        self.require(operation.roles())
    }

    /// Refused unless the user's role is one of `roles`.
    fn require(&self, roles: &[Role]) -> Result<(), AuthError> {
        if roles.contains(&self.role) {
            Ok(())
        } else {
            Err(AuthError::Forbidden {
                role: self.role,
                allowed: roles
                    .iter()
                    .map(|r| r.name())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
        }
    }
}

/// Why a request was not let through.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AuthError {
    /// No token, or one nobody holds.
    #[error("a valid bearer token is needed (Authorization: Bearer <token>)")]
    Unauthenticated,
    /// The token's role may not do this.
    #[error("the {} role may not do this; it needs one of: {allowed}", role.name())]
    Forbidden {
        /// The user's role.
        role: Role,
        /// The roles that may.
        allowed: String,
    },
    /// Too many failures from this peer.
    #[error("too many failed attempts; wait a minute")]
    RateLimited,
    /// The database failed.
    #[error(transparent)]
    Db(#[from] DbError),
}

/// The SHA-256 of a token, hex: the form the users table stores.
pub fn hash_token(token: &str) -> String {
    hex(&digest(token))
}

/// The SHA-256 of a token: the key of the checked-token cache, computed on every request
/// without an allocation (the hex form is only made for the database).
fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

/// A digest as the users table stores it, lower-case hex.
fn hex(digest: &[u8; 32]) -> String {
    let mut out = String::with_capacity(64);
    push_hex(&mut out, digest);
    out
}

/// Appends `bytes` as lower-case hex: every request hashes its token, so no `format!` per byte.
fn push_hex(out: &mut String, bytes: &[u8]) {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    for b in bytes {
        out.push(char::from(DIGITS[usize::from(b >> 4)]));
        out.push(char::from(DIGITS[usize::from(b & 0x0f)]));
    }
}

/// A new random token.
pub fn new_token() -> Result<String, getrandom::Error> {
    let mut bytes = [0u8; TOKEN_BYTES];
    getrandom::fill(&mut bytes)?;
    let mut token = String::from(TOKEN_PREFIX);
    push_hex(&mut token, &bytes);
    Ok(token)
}

/// The token of an `Authorization` value (`Bearer <token>`), if it has one.
pub fn bearer(header: Option<&str>) -> Option<&str> {
    header
        .and_then(|h| h.strip_prefix("Bearer "))
        .map(str::trim)
        .filter(|t| !t.is_empty())
}

/// The token of an HTTP `Authorization` value, whose scheme is case-insensitive (RFC 9110):
/// `Bearer <token>`, `bearer <token>`, ….
pub fn bearer_any_case(header: Option<&str>) -> Option<&str> {
    header
        .and_then(|h| match (h.get(..7), h.get(7..)) {
            (Some(scheme), Some(token)) if scheme.eq_ignore_ascii_case("bearer ") => Some(token),
            _ => None,
        })
        .map(str::trim)
        .filter(|t| !t.is_empty())
}

/// Checks tokens against the database, with per-peer failure limits.
#[derive(Debug)]
pub struct Auth {
    db: Db,
    failures: Mutex<HashMap<IpAddr, (u32, Instant)>>,
    /// Token digest → user, with when it was checked. Read by every request, written once per
    /// token every [`CACHE_TTL`]: a read lock, so concurrent requests do not queue on it.
    cache: RwLock<HashMap<[u8; 32], (User, Instant)>>,
}

impl Auth {
    /// An authenticator over the users table.
    pub fn new(db: Db) -> Self {
        Self {
            db,
            failures: Mutex::new(HashMap::new()),
            cache: RwLock::new(HashMap::new()),
        }
    }

    fn failures(&self) -> std::sync::MutexGuard<'_, HashMap<IpAddr, (u32, Instant)>> {
        self.failures.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The user a token checked within the last [`CACHE_TTL`] names, without waiting: the
    /// common case of [`Auth::authenticate`], which a caller may try first.
    pub fn cached(&self, token: &str) -> Option<User> {
        self.cached_digest(&digest(token))
    }

    fn cached_digest(&self, digest: &[u8; 32]) -> Option<User> {
        let cache = self.cache.read().unwrap_or_else(|e| e.into_inner());
        cache
            .get(digest)
            .filter(|(_, at)| at.elapsed() < CACHE_TTL)
            .map(|(user, _)| user.clone())
    }

    /// The user holding a bearer token (taken out of its header by [`bearer`] or
    /// [`bearer_any_case`]).
    ///
    /// A valid token is always let in, even from an address that is locked out: the lockout is
    /// for guesses, and behind a ward's NAT or a reverse proxy every tablet shares one address,
    /// so someone else's guesses must never refuse a nurse's emergency stop or heartbeat. Only a
    /// wrong token from a locked-out address is refused with [`AuthError::RateLimited`]; a
    /// lockout is logged (the address, never the tokens tried).
    pub async fn authenticate(
        &self,
        token: Option<&str>,
        peer: Option<IpAddr>,
    ) -> Result<User, AuthError> {
        if let Some(u) = self.lookup(token.map(digest)).await? {
            return Ok(u);
        }
        // Only a wrong token counts toward the limit: a request with none is not a guess.
        if let (Some(ip), Some(_)) = (peer, token) {
            let mut f = self.failures();
            let entry = f.entry(ip).or_insert((0, Instant::now()));
            if entry.1.elapsed() > FAILURE_WINDOW {
                *entry = (0, Instant::now());
            }
            if entry.0 >= MAX_FAILURES {
                return Err(AuthError::RateLimited);
            }
            entry.0 += 1;
            if entry.0 == MAX_FAILURES {
                tracing::warn!(
                    peer = %ip,
                    failures = MAX_FAILURES,
                    window_s = FAILURE_WINDOW.as_secs(),
                    "wrong tokens: this address is locked out (valid tokens still get in)"
                );
            }
        }
        Err(AuthError::Unauthenticated)
    }

    /// The active user holding a token digest, from the cache or the database.
    async fn lookup(&self, digest: Option<[u8; 32]>) -> Result<Option<User>, AuthError> {
        let Some(d) = digest else { return Ok(None) };
        if let Some(user) = self.cached_digest(&d) {
            return Ok(Some(user));
        }
        let user = self.db.user_by_token_hash(&hex(&d)).await?.and_then(|u| {
            Role::parse(&u.role).map(|role| User {
                id: u.id,
                name: u.name,
                role,
            })
        });
        if let Some(u) = &user {
            let mut cache = self.cache.write().unwrap_or_else(|e| e.into_inner());
            // Forget stale entries now and then so the cache stays small.
            if cache.len() > 1024 {
                cache.retain(|_, (_, at)| at.elapsed() < CACHE_TTL);
            }
            cache.insert(d, (u.clone(), Instant::now()));
        }
        Ok(user)
    }

    /// Resolves once `token` (from [`bearer`] or [`bearer_any_case`]) no longer names an active user (`nursebot token
    /// revoke`), checked against the database itself every [`CACHE_TTL`]: a stream opened with
    /// the token ends on it, within that interval of the revocation. A database that does not
    /// answer is not a revocation (the check is tried again).
    pub fn until_revoked(
        self: &Arc<Self>,
        token: Option<&str>,
    ) -> impl Future<Output = ()> + Send + use<> {
        let this = self.clone();
        let digest = token.map(digest);
        async move {
            let Some(digest) = digest else { return };
            let hash = hex(&digest);
            let mut every = tokio::time::interval(CACHE_TTL);
            every.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                every.tick().await;
                match this.db.user_by_token_hash(&hash).await {
                    Ok(Some(_)) => {}
                    Ok(None) => {
                        this.cache
                            .write()
                            .unwrap_or_else(|e| e.into_inner())
                            .remove(&digest);
                        return;
                    }
                    Err(e) => tracing::warn!(error = %e, "checking a stream's token"),
                }
            }
        }
    }

    /// Creates a user and returns its token (the only time the token exists in the clear).
    pub async fn create(&self, name: &str, role: Role) -> Result<String, AuthError> {
        let token = new_token().map_err(|e| {
            AuthError::Db(DbError::Conflict(format!("no randomness for a token: {e}")))
        })?;
        self.db
            .create_user(name, role.name(), &hash_token(&token))
            .await?;
        Ok(token)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_random_prefixed_and_hashed_one_way() {
        let a = new_token().unwrap();
        let b = new_token().unwrap();
        assert_ne!(a, b);
        assert!(a.starts_with(TOKEN_PREFIX) && a.len() == TOKEN_PREFIX.len() + 64);
        assert_eq!(hash_token(&a), hash_token(&a));
        assert_ne!(hash_token(&a), hash_token(&b));
        assert!(!hash_token(&a).contains(&a[4..]));
        // Stored hashes from before stay valid: the FIPS 180-2 example, lower-case hex.
        assert_eq!(
            hash_token("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        assert!(
            a[TOKEN_PREFIX.len()..]
                .bytes()
                .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase())
        );
    }

    #[test]
    fn a_token_comes_out_of_its_header_the_scheme_in_any_case_over_http() {
        for header in ["Bearer nbt_x", "bearer nbt_x", "BEARER  nbt_x "] {
            assert_eq!(bearer_any_case(Some(header)), Some("nbt_x"), "{header}");
        }
        for header in ["Basic nbt_x", "Bearer ", "Bearer", "nbt_x", "Bearé nbt_x"] {
            assert_eq!(bearer_any_case(Some(header)), None, "{header}");
        }
        // gRPC metadata keeps the exact scheme.
        assert_eq!(bearer(Some("Bearer nbt_x")), Some("nbt_x"));
        assert_eq!(bearer(Some("bearer nbt_x")), None);
    }

    #[test]
    fn a_role_outside_the_list_is_forbidden_with_the_roles_that_may() {
        let u = User {
            id: 1,
            name: "r".into(),
            role: Role::Reviewer,
        };
        assert!(u.require(&[Role::Reviewer, Role::Admin]).is_ok());
        let e = u
            .require(&[Role::Nurse, Role::Admin])
            .unwrap_err()
            .to_string();
        assert!(e.contains("reviewer") && e.contains("nurse, admin"), "{e}");
    }
}
