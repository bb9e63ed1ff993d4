//! `nursebot serve --config-file serve.toml`: the serve configuration file, so a deployment is one
//! file. Every `serve` flag has a key of the same name (dashes as underscores: the robot parameter
//! file, flag `--robot`, is the key `robot`); a flag given on the command line overrides its key;
//! `--print-config` prints the effective settings. Unknown keys and bad values are refused naming
//! the key. Relative paths in the file are taken from the file's own directory, so a deployment
//! directory can be moved whole.

use serde::{Deserialize, Serialize};
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};

/// REST and web app address when neither flag nor file names one.
pub const DEFAULT_HTTP: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 8080);
/// gRPC address when neither flag nor file names one.
pub const DEFAULT_GRPC: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 50051);
/// Database file when neither flag nor file names one.
pub const DEFAULT_DB: &str = "data/nursebot.db";
/// Noise seed of the simulated robot when neither flag nor file names one.
pub const DEFAULT_SEED: u64 = 1;

/// One `serve` setting per flag, each optional: what a file or the command line says (the
/// flags' help is each setting's).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize, clap::Args)]
#[serde(deny_unknown_fields)]
pub struct ServeSettings {
    /// Robot parameter file; the shipped defaults (config/robot.toml) without it. (`--config`,
    /// its old name, still works.)
    #[arg(long = "robot", alias = "config", value_name = "FILE")]
    pub robot: Option<PathBuf>,
    /// Mechanism parameter file (TOML: [geometry], [limits], [mass]); the shipped defaults
    /// (config/mechanism.toml) without it.
    #[arg(long, value_name = "FILE")]
    pub mechanism: Option<PathBuf>,
    /// REST and web app address [default: 127.0.0.1:8080].
    #[arg(long, value_name = "ADDR")]
    pub http: Option<SocketAddr>,
    /// gRPC address [default: 127.0.0.1:50051].
    #[arg(long, value_name = "ADDR")]
    pub grpc: Option<SocketAddr>,
    /// SQLite database file, created and migrated on first start (only `serve` creates one).
    /// One server per database: a second `serve` on it refuses to start [default:
    /// data/nursebot.db].
    #[arg(long, value_name = "PATH")]
    pub db: Option<PathBuf>,
    /// Noise seed of the simulated robot [default: 1].
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
    /// Hardware file (config/hardware.example.toml): which devices are drives on a fieldbus;
    /// every device is simulated without it.
    #[arg(long, value_name = "FILE")]
    pub hardware: Option<PathBuf>,
    /// Keep raw telemetry and pressure maps this many days after their transfer ended (0–36500),
    /// or `forever`; pruned at start and every 6 hours. Summaries, surveys and the event log
    /// are kept for ever [default: 90].
    #[arg(long, value_name = "DAYS")]
    pub retain_raw_days: Option<crate::retention::Retention>,
    /// PEM certificate (chain) both ports serve TLS with; needs --tls-key.
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// PEM certificate of the authority that signs gRPC clients' certificates: with it, every
    /// gRPC client must present one (mTLS; the bearer token is still required).
    #[arg(long, value_name = "FILE")]
    pub grpc_client_ca: Option<PathBuf>,
    /// Serve plain HTTP and gRPC on a non-loopback address (refused without it): only when
    /// something else encrypts the traffic, e.g. a reverse proxy on this machine.
    #[arg(long, num_args = 0, default_missing_value = "true")]
    pub insecure_http: Option<bool>,
    /// The fleet server to sync this robot's records to (`nursebot fleet serve`), e.g.
    /// http://fleet.ward:8090; needs --fleet-token-file and --fleet-robot-id. The robot never
    /// waits on it.
    #[arg(long, value_name = "URL")]
    pub fleet_url: Option<String>,
    /// File holding this robot's fleet token (`nursebot fleet token create --role robot`).
    #[arg(long, value_name = "FILE")]
    pub fleet_token_file: Option<PathBuf>,
    /// This robot's id on the fleet (the token's robot).
    #[arg(long, value_name = "ID")]
    pub fleet_robot_id: Option<String>,
    /// PEM certificate(s) this robot trusts for an https:// --fleet-url: the fleet's own
    /// (`nursebot cert self-signed`) or the authority that signed it; a fleet presenting any
    /// other certificate is refused and nothing is sent. Required with https://.
    #[arg(long, value_name = "FILE")]
    pub fleet_ca: Option<PathBuf>,
    /// Reverse proxies whose X-Forwarded-For names the client (addresses or networks,
    /// comma-separated: 127.0.0.1,10.0.0.0/24): per-client limits and their logs then use the
    /// forwarded address (the rightmost hop that is not a listed proxy). None by default: the
    /// header is ignored [default: none].
    #[arg(long, value_name = "ADDR[/PREFIX]", value_delimiter = ',')]
    pub trusted_proxies: Option<Vec<crate::proxy::ProxyNet>>,
}

/// The settings `serve` runs with, every default filled in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Effective {
    /// Robot parameter file; the shipped defaults without it.
    pub robot: Option<PathBuf>,
    /// Mechanism parameter file; the shipped defaults without it.
    pub mechanism: Option<PathBuf>,
    /// REST and web app address.
    pub http: SocketAddr,
    /// gRPC address.
    pub grpc: SocketAddr,
    /// SQLite database file.
    pub db: PathBuf,
    /// Noise seed.
    pub seed: u64,
    /// Hardware file; every device simulated without it.
    pub hardware: Option<PathBuf>,
    /// How long raw telemetry and pressure maps are kept.
    pub retain_raw_days: crate::retention::Retention,
    /// TLS files, when both certificate and key are given.
    pub tls: Option<crate::tls::TlsFiles>,
    /// Plain HTTP on a network address allowed.
    pub insecure_http: bool,
    /// The fleet sync, when a fleet is configured.
    pub fleet: Option<FleetSettings>,
    /// Reverse proxies whose `X-Forwarded-For` is believed; none by default.
    pub trusted_proxies: Vec<crate::proxy::ProxyNet>,
}

/// Where and as whom the robot syncs to a fleet (all of `fleet_url`, `fleet_token_file` and
/// `fleet_robot_id`; `fleet_ca` exactly when the URL is `https://`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetSettings {
    /// The fleet server's URL, without a trailing slash.
    pub url: String,
    /// File holding this robot's fleet token.
    pub token_file: PathBuf,
    /// This robot's id on the fleet.
    pub robot_id: String,
    /// The certificates trusted for an `https://` fleet.
    pub ca: Option<PathBuf>,
}

/// Reads a serve configuration file; an unknown key or a bad value is refused naming it.
pub fn read(path: &Path) -> anyhow::Result<ServeSettings> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        anyhow::anyhow!("cannot read the serve config file {}: {e}", path.display())
    })?;
    let mut settings: ServeSettings = toml::from_str(&text)
        .map_err(|e| anyhow::anyhow!("serve config file {}: {e}", path.display()))?;
    let base = path.parent().unwrap_or(Path::new(""));
    for p in [
        &mut settings.robot,
        &mut settings.mechanism,
        &mut settings.db,
        &mut settings.hardware,
        &mut settings.tls_cert,
        &mut settings.tls_key,
        &mut settings.grpc_client_ca,
        &mut settings.fleet_token_file,
        &mut settings.fleet_ca,
    ]
    .into_iter()
    .flatten()
    {
        if p.is_relative() {
            *p = base.join(&*p);
        }
    }
    Ok(settings)
}

impl ServeSettings {
    /// These settings where set, `file`'s elsewhere: the command line overrides the file.
    pub fn over(self, file: ServeSettings) -> ServeSettings {
        ServeSettings {
            robot: self.robot.or(file.robot),
            mechanism: self.mechanism.or(file.mechanism),
            http: self.http.or(file.http),
            grpc: self.grpc.or(file.grpc),
            db: self.db.or(file.db),
            seed: self.seed.or(file.seed),
            hardware: self.hardware.or(file.hardware),
            retain_raw_days: self.retain_raw_days.or(file.retain_raw_days),
            tls_cert: self.tls_cert.or(file.tls_cert),
            tls_key: self.tls_key.or(file.tls_key),
            grpc_client_ca: self.grpc_client_ca.or(file.grpc_client_ca),
            insecure_http: self.insecure_http.or(file.insecure_http),
            fleet_url: self.fleet_url.or(file.fleet_url),
            fleet_token_file: self.fleet_token_file.or(file.fleet_token_file),
            fleet_robot_id: self.fleet_robot_id.or(file.fleet_robot_id),
            fleet_ca: self.fleet_ca.or(file.fleet_ca),
            trusted_proxies: self.trusted_proxies.or(file.trusted_proxies),
        }
    }

    /// Fills in the defaults and checks the TLS keys go together.
    pub fn effective(self) -> anyhow::Result<Effective> {
        let tls = match (self.tls_cert, self.tls_key) {
            (Some(cert), Some(key)) => Some(crate::tls::TlsFiles {
                cert,
                key,
                grpc_client_ca: self.grpc_client_ca,
            }),
            (Some(_), None) => {
                anyhow::bail!(
                    "tls_cert (--tls-cert) is set but tls_key (--tls-key) is not: give both"
                )
            }
            (None, Some(_)) => {
                anyhow::bail!(
                    "tls_key (--tls-key) is set but tls_cert (--tls-cert) is not: give both"
                )
            }
            (None, None) => {
                if self.grpc_client_ca.is_some() {
                    anyhow::bail!(
                        "grpc_client_ca (--grpc-client-ca) needs TLS: set tls_cert and tls_key too"
                    );
                }
                None
            }
        };
        let fleet = match (self.fleet_url, self.fleet_token_file, self.fleet_robot_id) {
            (None, None, None) if self.fleet_ca.is_some() => anyhow::bail!(
                "fleet_ca (--fleet-ca) is set but no fleet is: set fleet_url, fleet_token_file \
                 and fleet_robot_id too"
            ),
            (None, None, None) => None,
            (Some(url), Some(token_file), Some(robot_id)) => {
                let https = url.starts_with("https://");
                if !(https || url.starts_with("http://")) {
                    anyhow::bail!(
                        "fleet_url (--fleet-url) `{url}` must start with http:// or https://"
                    );
                }
                match (https, &self.fleet_ca) {
                    (true, None) => anyhow::bail!(
                        "fleet_url (--fleet-url) `{url}` is https:// but fleet_ca (--fleet-ca) is \
                         not set: name the PEM certificate(s) the robot trusts for the fleet (the \
                         fleet's own, or the authority that signed it)"
                    ),
                    (false, Some(_)) => anyhow::bail!(
                        "fleet_ca (--fleet-ca) is set but fleet_url (--fleet-url) `{url}` is plain \
                         http://: use https:// or drop fleet_ca"
                    ),
                    _ => {}
                }
                if !crate::fleet::wire::valid_robot_id(&robot_id) {
                    anyhow::bail!(
                        "fleet_robot_id (--fleet-robot-id) must be 1–{} characters of A–Z a–z 0–9 . _ -",
                        crate::fleet::wire::MAX_ROBOT_ID_LEN
                    );
                }
                Some(FleetSettings {
                    url: url.trim_end_matches('/').to_string(),
                    token_file,
                    robot_id,
                    ca: self.fleet_ca,
                })
            }
            _ => anyhow::bail!(
                "fleet_url (--fleet-url), fleet_token_file (--fleet-token-file) and \
                 fleet_robot_id (--fleet-robot-id) go together: give all three or none"
            ),
        };
        Ok(Effective {
            fleet,
            robot: self.robot,
            mechanism: self.mechanism,
            http: self.http.unwrap_or(DEFAULT_HTTP),
            grpc: self.grpc.unwrap_or(DEFAULT_GRPC),
            db: self.db.unwrap_or_else(|| PathBuf::from(DEFAULT_DB)),
            seed: self.seed.unwrap_or(DEFAULT_SEED),
            hardware: self.hardware,
            retain_raw_days: self.retain_raw_days.unwrap_or_default(),
            tls,
            insecure_http: self.insecure_http.unwrap_or(false),
            trusted_proxies: self.trusted_proxies.unwrap_or_default(),
        })
    }
}

fn toml_string(s: &str) -> String {
    toml::Value::String(s.to_string()).to_string()
}

fn toml_path(p: &Path) -> String {
    toml_string(&p.to_string_lossy())
}

impl Effective {
    /// The effective settings as a serve configuration file (what `--print-config` prints): every
    /// key, the unset ones as comments saying what is used instead.
    pub fn to_toml(&self) -> String {
        let unset = |key: &str, instead: &str| format!("# {key} is not set: {instead}\n");
        let mut out =
            String::from("# nursebot serve: effective settings (flags over file over defaults)\n");
        match &self.robot {
            Some(p) => out += &format!("robot = {}\n", toml_path(p)),
            None => out += &unset("robot", "the shipped robot parameters (config/robot.toml)"),
        }
        match &self.mechanism {
            Some(p) => out += &format!("mechanism = {}\n", toml_path(p)),
            None => {
                out += &unset(
                    "mechanism",
                    "the shipped mechanism parameters (config/mechanism.toml)",
                )
            }
        }
        out += &format!("http = {}\n", toml_string(&self.http.to_string()));
        out += &format!("grpc = {}\n", toml_string(&self.grpc.to_string()));
        out += &format!("db = {}\n", toml_path(&self.db));
        out += &format!("seed = {}\n", self.seed);
        match &self.hardware {
            Some(p) => out += &format!("hardware = {}\n", toml_path(p)),
            None => out += &unset("hardware", "every device simulated"),
        }
        out += &match self.retain_raw_days {
            crate::retention::Retention::Forever => "retain_raw_days = \"forever\"\n".to_string(),
            crate::retention::Retention::Days(d) => format!("retain_raw_days = {d}\n"),
        };
        match &self.tls {
            Some(t) => {
                out += &format!("tls_cert = {}\n", toml_path(&t.cert));
                out += &format!("tls_key = {}\n", toml_path(&t.key));
                match &t.grpc_client_ca {
                    Some(ca) => out += &format!("grpc_client_ca = {}\n", toml_path(ca)),
                    None => out += &unset("grpc_client_ca", "gRPC clients need no certificate"),
                }
            }
            None => {
                out += &unset(
                    "tls_cert",
                    "plain HTTP and gRPC (loopback only unless insecure_http)",
                );
                out += &unset("tls_key", "no TLS");
                out += &unset("grpc_client_ca", "gRPC clients need no certificate");
            }
        }
        out += &format!("insecure_http = {}\n", self.insecure_http);
        match &self.fleet {
            Some(f) => {
                out += &format!("fleet_url = {}\n", toml_string(&f.url));
                out += &format!("fleet_token_file = {}\n", toml_path(&f.token_file));
                out += &format!("fleet_robot_id = {}\n", toml_string(&f.robot_id));
                match &f.ca {
                    Some(ca) => out += &format!("fleet_ca = {}\n", toml_path(ca)),
                    None => out += &unset("fleet_ca", "a plain http:// fleet"),
                }
            }
            None => out += &unset("fleet_url", "no fleet sync (records stay on this robot)"),
        }
        if self.trusted_proxies.is_empty() {
            out +=
                "# trusted_proxies is empty: X-Forwarded-For is ignored, the peer is the client\n";
        }
        let nets: Vec<String> = self
            .trusted_proxies
            .iter()
            .map(|n| toml_string(&n.to_string()))
            .collect();
        out += &format!("trusted_proxies = [{}]\n", nets.join(", "));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_the_file_and_the_printout_reads_back() {
        let file: ServeSettings = toml::from_str(
            "http = \"127.0.0.1:9000\"\nseed = 7\ndb = \"/var/lib/nursebot/n.db\"\n",
        )
        .unwrap();
        let flags = ServeSettings {
            http: Some("127.0.0.1:9001".parse().unwrap()),
            ..Default::default()
        };
        let e = flags.over(file).effective().unwrap();
        assert_eq!(e.http.port(), 9001);
        assert!(e.trusted_proxies.is_empty(), "none by default");
        assert_eq!(e.seed, 7);
        assert_eq!(e.grpc.port(), 50051);
        let back: ServeSettings = toml::from_str(&e.to_toml()).unwrap();
        assert_eq!(back.clone().effective().unwrap(), e);
    }

    #[test]
    fn trusted_proxies_are_read_printed_and_a_bad_entry_named() {
        let file: ServeSettings =
            toml::from_str("trusted_proxies = [\"127.0.0.1\", \"10.0.0.0/24\"]\n").unwrap();
        let e = ServeSettings::default().over(file).effective().unwrap();
        let printed: Vec<String> = e.trusted_proxies.iter().map(|n| n.to_string()).collect();
        assert_eq!(printed, ["127.0.0.1", "10.0.0.0/24"]);
        let back: ServeSettings = toml::from_str(&e.to_toml()).unwrap();
        assert_eq!(back.effective().unwrap(), e);
        let e =
            toml::from_str::<ServeSettings>("trusted_proxies = [\"proxy.ward\"]\n").unwrap_err();
        assert!(e.to_string().contains("trusted_proxies"), "{e}");
        assert!(e.to_string().contains("proxy.ward"), "{e}");
    }

    #[test]
    fn an_unknown_key_and_a_bad_value_are_named() {
        let e = toml::from_str::<ServeSettings>("htp = \"127.0.0.1:1\"\n").unwrap_err();
        assert!(e.to_string().contains("htp"), "{e}");
        let e = toml::from_str::<ServeSettings>("grpc = \"nowhere\"\n").unwrap_err();
        assert!(e.to_string().contains("grpc"), "{e}");
        let half = ServeSettings {
            tls_cert: Some("c.pem".into()),
            ..Default::default()
        };
        let e = half.effective().unwrap_err();
        assert!(e.to_string().contains("tls_key"), "{e}");
    }

    #[test]
    fn an_https_fleet_needs_fleet_ca_and_a_plain_one_refuses_it() {
        let fleet = |url: &str, ca: Option<&str>| ServeSettings {
            fleet_url: Some(url.into()),
            fleet_token_file: Some("fleet.token".into()),
            fleet_robot_id: Some("ward3-a".into()),
            fleet_ca: ca.map(PathBuf::from),
            ..Default::default()
        };
        let e = fleet("https://fleet.ward:8090", None)
            .effective()
            .unwrap_err();
        assert!(e.to_string().contains("fleet_ca (--fleet-ca)"), "{e}");
        let e = fleet("http://fleet.ward:8090", Some("ca.pem"))
            .effective()
            .unwrap_err();
        assert!(e.to_string().contains("plain"), "{e}");
        let e = ServeSettings {
            fleet_ca: Some("ca.pem".into()),
            ..Default::default()
        }
        .effective()
        .unwrap_err();
        assert!(e.to_string().contains("no fleet"), "{e}");
        let ok = fleet("https://fleet.ward:8090/", Some("ca.pem"))
            .effective()
            .unwrap();
        let f = ok.fleet.clone().expect("a fleet");
        assert_eq!(f.url, "https://fleet.ward:8090");
        assert_eq!(f.ca, Some(PathBuf::from("ca.pem")));
        let back: ServeSettings = toml::from_str(&ok.to_toml()).unwrap();
        assert_eq!(back.effective().unwrap(), ok);
    }
}
