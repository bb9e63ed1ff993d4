//! Bearer tokens with roles: generated at random, shown once, stored only as SHA-256 hashes. The
//! same check serves REST (`Authorization` header) and gRPC (`authorization` metadata). Repeated
//! failures from one peer are rate-limited, so tokens cannot be guessed at speed. Tokens never
//! appear in logs: only a user's id, name and role do.

use crate::db::{Db, DbError};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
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
    /// Refused unless the user's role is one of `roles`.
    pub fn require(&self, roles: &[Role]) -> Result<(), AuthError> {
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

/// The SHA-256 of a token, hex.
pub fn hash_token(token: &str) -> String {
    Sha256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// A new random token.
pub fn new_token() -> Result<String, getrandom::Error> {
    let mut bytes = [0u8; TOKEN_BYTES];
    getrandom::fill(&mut bytes)?;
    Ok(format!(
        "{TOKEN_PREFIX}{}",
        bytes.iter().map(|b| format!("{b:02x}")).collect::<String>()
    ))
}

/// Checks tokens against the database, with per-peer failure limits.
#[derive(Debug)]
pub struct Auth {
    db: Db,
    failures: Mutex<HashMap<IpAddr, (u32, Instant)>>,
    /// Token hash → user, with when it was checked.
    cache: Mutex<HashMap<String, (User, Instant)>>,
}

impl Auth {
    /// An authenticator over the users table.
    pub fn new(db: Db) -> Self {
        Self {
            db,
            failures: Mutex::new(HashMap::new()),
            cache: Mutex::new(HashMap::new()),
        }
    }

    fn failures(&self) -> std::sync::MutexGuard<'_, HashMap<IpAddr, (u32, Instant)>> {
        self.failures.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The user holding the bearer token in an `Authorization` value (`Bearer <token>`).
    pub async fn authenticate(
        &self,
        header: Option<&str>,
        peer: Option<IpAddr>,
    ) -> Result<User, AuthError> {
        if let Some(ip) = peer {
            let mut f = self.failures();
            if let Some((n, since)) = f.get(&ip).copied() {
                if since.elapsed() > FAILURE_WINDOW {
                    f.remove(&ip);
                } else if n >= MAX_FAILURES {
                    return Err(AuthError::RateLimited);
                }
            }
        }
        let token = header
            .and_then(|h| h.strip_prefix("Bearer "))
            .map(str::trim)
            .filter(|t| !t.is_empty());
        let hash = token.map(hash_token);
        if let Some(h) = &hash {
            let cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
            if let Some((user, at)) = cache.get(h)
                && at.elapsed() < CACHE_TTL
            {
                return Ok(user.clone());
            }
        }
        let user = match &hash {
            Some(h) => self.db.user_by_token_hash(h).await?,
            None => None,
        };
        match user.and_then(|u| {
            Role::parse(&u.role).map(|role| User {
                id: u.id,
                name: u.name,
                role,
            })
        }) {
            Some(u) => {
                if let Some(h) = hash {
                    let mut cache = self.cache.lock().unwrap_or_else(|e| e.into_inner());
                    // Forget stale entries now and then so the cache stays small.
                    if cache.len() > 1024 {
                        cache.retain(|_, (_, at)| at.elapsed() < CACHE_TTL);
                    }
                    cache.insert(h, (u.clone(), Instant::now()));
                }
                Ok(u)
            }
            None => {
                // Only a wrong token counts toward the limit: a request with none is not a guess.
                if let (Some(ip), Some(_)) = (peer, token) {
                    let mut f = self.failures();
                    let entry = f.entry(ip).or_insert((0, Instant::now()));
                    entry.0 += 1;
                }
                Err(AuthError::Unauthenticated)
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
