//! Tables in docs/ that are generated from the code, and the test that keeps them true: the role
//! matrix of every REST route and gRPC method (docs/SECURITY.md). A test fails when a table and the
//! code differ; `NURSEBOT_WRITE_DOCS=1 cargo test -p nursebot-server docs_tables` rewrites it.

use crate::auth::Role;
use std::fmt::Write as _;

/// The role table: one row per REST route and gRPC method, a column per role.
pub(crate) fn role_table() -> String {
    let mut out = String::from("| Route or method |");
    for role in Role::ALL {
        let _ = write!(out, " {} |", role.name());
    }
    out.push_str("\n|---|");
    out.push_str(&":-:|".repeat(Role::ALL.len()));
    out.push('\n');
    let mut row = |name: String, roles: &[Role]| {
        let _ = write!(out, "| {name} |");
        for role in Role::ALL {
            out.push_str(if roles.contains(&role) {
                " ✓ |"
            } else {
                " |"
            });
        }
        out.push('\n');
    };
    for path in crate::rest::PUBLIC {
        row(format!("`GET {path}` (no token)"), &Role::ALL);
    }
    for path in crate::web::ROUTES {
        row(format!("`GET {path}` (web app, no token)"), &Role::ALL);
    }
    for (method, path, roles) in crate::rest::rest_role_matrix() {
        row(format!("`{method} {path}`"), &roles);
    }
    for (method, roles) in crate::grpc::grpc_role_matrix() {
        row(format!("gRPC `{method}`"), &roles);
    }
    out
}

/// docs/SECURITY.md's role table.
const SECURITY_TABLE: doc_tables::DocTable<'static> = doc_tables::DocTable {
    doc: "docs/SECURITY.md",
    marker: "role-table",
    origin: "generated; see server/src/docs_tables.rs",
    what: "role table",
    refresh: "NURSEBOT_WRITE_DOCS=1 cargo test -p nursebot-server docs_tables",
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_security_docs_role_table_is_the_code() {
        SECURITY_TABLE
            .check(&role_table())
            .unwrap_or_else(|e| panic!("{e}"));
    }

    #[test]
    fn the_role_table_has_a_row_for_every_route_and_method() {
        let rows = role_table().lines().count() - 2;
        assert_eq!(
            rows,
            crate::rest::PUBLIC.len()
                + crate::web::ROUTES.len()
                + crate::rest::rest_role_matrix().len()
                + crate::grpc::grpc_role_matrix().len()
        );
        // The emergency stop is open to every role, over both APIs.
        let table = role_table();
        let stops: Vec<&str> = table
            .lines()
            .filter(|l| l.contains("/robot/emergency-stop`") || l.contains("/EmergencyStop`"))
            .collect();
        assert_eq!(stops.len(), 2, "{table}");
        assert!(
            stops
                .iter()
                .all(|l| l.matches('✓').count() == Role::ALL.len())
        );
    }

    /// The README's words on roles agree with the role table: a role it says may do
    /// "everything" may call every route and method; and what the admin may not do (the nurse's
    /// comfort survey) is named there.
    #[test]
    fn the_readmes_words_on_roles_agree_with_the_role_table() {
        let readme = std::fs::read_to_string(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../README.md"),
        )
        .unwrap();
        let roles = readme
            .split("\nRoles: ")
            .nth(1)
            .and_then(|r| r.split(". ").next())
            .expect("the README's `Roles: ` sentence");
        let rest = crate::rest::rest_role_matrix();
        let grpc = crate::grpc::grpc_role_matrix();
        for role in Role::ALL {
            let denied: Vec<String> = rest
                .iter()
                .filter(|(_, _, r)| !r.contains(&role))
                .map(|(m, p, _)| format!("{m} {p}"))
                .chain(
                    grpc.iter()
                        .filter(|(_, r)| !r.contains(&role))
                        .map(|(m, _)| m.to_string()),
                )
                .collect();
            let says = format!("`{}` (everything)", role.name());
            assert!(
                denied.is_empty() || !roles.contains(&says),
                "the README says {says}, but the role may not call {denied:?}"
            );
        }
        let admin_denied: Vec<_> = rest
            .iter()
            .filter(|(_, _, r)| !r.contains(&Role::Admin))
            .map(|(_, p, _)| *p)
            .collect();
        for path in admin_denied {
            let what = path.rsplit('/').next().unwrap_or(path);
            assert!(
                roles.contains(what),
                "admin may not call {path}; the README's roles sentence does not say so: {roles}"
            );
        }
    }
}
