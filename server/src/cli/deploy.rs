//! The deployment commands: `nursebot cert self-signed` (a certificate and key for a first
//! install), `nursebot audit verify` (checks the audit hash chain) and `nursebot backup` (a
//! consistent online copy of the database, checked before it is put in place).

use anyhow::Context;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Exit status of `audit verify` when the chain or a record it covers was tampered with.
pub const EXIT_TAMPERED: u8 = 1;

#[derive(Debug, clap::Args)]
pub(super) struct CertArgs {
    #[command(subcommand)]
    action: CertAction,
}

#[derive(Debug, clap::Subcommand)]
enum CertAction {
    /// Makes a self-signed certificate (cert.pem) and its private key (key.pem, mode 0600) for
    /// `serve --tls-cert DIR/cert.pem --tls-key DIR/key.pem`. Each tablet must then trust
    /// cert.pem (docs/DEPLOYMENT.md says how); a hospital CA's certificate is better where there
    /// is one.
    SelfSigned {
        /// Directory to write cert.pem and key.pem into (created if needed; existing files are
        /// not overwritten).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// A name or IP address the tablets use to reach the robot (repeat for several); the
        /// certificate is valid only for these.
        #[arg(long = "host", value_name = "NAME", required = true)]
        hosts: Vec<String>,
    },
}

#[derive(Debug, clap::Args)]
pub(super) struct AuditArgs {
    #[command(subcommand)]
    action: AuditAction,
}

#[derive(Debug, clap::Subcommand)]
enum AuditAction {
    /// Checks the audit hash chain over the safety records (events and surveys) and reports the
    /// first record that was changed, removed or inserted out of order. Safe on a database the
    /// server is using. Prints the chain head (keep it elsewhere: it shows later that nothing
    /// was cut from the end). Exit status 0 when it verifies, 1 when it does not.
    Verify {
        /// SQLite database file.
        #[arg(long, value_name = "PATH")]
        db: PathBuf,
    },
}

#[derive(Debug, clap::Args)]
pub(super) struct BackupArgs {
    /// The database to copy (it may be in use by a running server).
    #[arg(long, value_name = "PATH")]
    db: PathBuf,
    /// Where to write the copy; must not exist yet.
    #[arg(long, value_name = "FILE")]
    to: PathBuf,
}

pub(super) fn cert(args: CertArgs) -> anyhow::Result<ExitCode> {
    match args.action {
        CertAction::SelfSigned { out, hosts } => {
            for h in &hosts {
                if h.trim().is_empty() {
                    anyhow::bail!("--host must not be empty");
                }
            }
            let cert_path = out.join("cert.pem");
            let key_path = out.join("key.pem");
            for p in [&cert_path, &key_path] {
                if p.exists() {
                    anyhow::bail!(
                        "--out: {} already exists; move it away or choose another directory",
                        p.display()
                    );
                }
            }
            let (cert, key) = crate::tls::self_signed(&hosts)?;
            std::fs::create_dir_all(&out)
                .with_context(|| format!("--out: creating {}", out.display()))?;
            write_private(&key_path, key.as_bytes())?;
            std::fs::write(&cert_path, cert)
                .with_context(|| format!("writing {}", cert_path.display()))?;
            println!(
                "wrote {} and {} for {}",
                cert_path.display(),
                key_path.display(),
                hosts.join(", ")
            );
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// Writes a file only its owner can read.
fn write_private(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    use std::io::Write;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    let mut f = options
        .open(path)
        .with_context(|| format!("creating {}", path.display()))?;
    f.write_all(bytes)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

async fn open_existing(db: &Path) -> anyhow::Result<crate::db::Db> {
    crate::db::Db::open_as_is(db)
        .await
        .with_context(|| format!("--db: opening the database {}", db.display()))
}

pub(super) async fn audit(args: AuditArgs) -> anyhow::Result<ExitCode> {
    match args.action {
        AuditAction::Verify { db } => {
            let database = open_existing(&db).await?;
            let report = database.audit_verify().await;
            database.close().await;
            let Some(report) = report? else {
                anyhow::bail!(
                    "{} has no audit chain: it was made by a nursebot without one; start the server on it once to chain its records",
                    db.display()
                );
            };
            match report.first_problem {
                None => {
                    println!(
                        "audit chain verified: {} records, head {}",
                        report.entries, report.head
                    );
                    Ok(ExitCode::SUCCESS)
                }
                Some(finding) => {
                    println!("audit chain NOT verified: {finding}");
                    Ok(ExitCode::from(EXIT_TAMPERED))
                }
            }
        }
    }
}

pub(super) async fn backup(args: BackupArgs) -> anyhow::Result<ExitCode> {
    if args.to.exists() {
        anyhow::bail!(
            "--to: {} already exists; a backup never overwrites a file",
            args.to.display()
        );
    }
    let dir = args
        .to
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.is_dir() {
        anyhow::bail!("--to: the directory {} does not exist", dir.display());
    }
    // Written under a temporary name and renamed once checked: a file at `--to` is always a
    // whole, verified copy.
    let mut partial = args.to.clone().into_os_string();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    let _ = std::fs::remove_file(&partial);
    let source = open_existing(&args.db).await?;
    let copied = source.backup_to(&partial).await;
    source.close().await;
    copied.with_context(|| format!("copying {} to {}", args.db.display(), partial.display()))?;

    let copy = open_existing(&partial).await?;
    let integrity = copy.integrity_check().await;
    let chain = copy.audit_verify().await;
    copy.close().await;
    let integrity = match integrity {
        Ok(i) if i == "ok" => Ok(()),
        Ok(i) => Err(anyhow::anyhow!(
            "the copy fails PRAGMA integrity_check: {i}"
        )),
        Err(e) => Err(anyhow::Error::from(e).context("checking the copy's integrity")),
    };
    if let Err(e) = integrity {
        let _ = std::fs::remove_file(&partial);
        return Err(e);
    }
    std::fs::rename(&partial, &args.to)
        .with_context(|| format!("renaming {} to {}", partial.display(), args.to.display()))?;
    let copied = format!(
        "backed up {} to {}: integrity ok",
        args.db.display(),
        args.to.display()
    );
    // A chain that does not verify is reported, but the copy is kept: it is the evidence.
    match chain? {
        None => println!("{copied}, no audit chain"),
        Some(r) => match r.first_problem {
            None => println!(
                "{copied}, audit chain verified: {} records, head {}",
                r.entries, r.head
            ),
            Some(f) => {
                println!("{copied}, but its audit chain is NOT verified: {f}");
                return Ok(ExitCode::from(EXIT_TAMPERED));
            }
        },
    }
    Ok(ExitCode::SUCCESS)
}
