//! Trusted reverse proxies (`serve --trusted-proxies`, key `trusted_proxies`): which peers may
//! say, in `X-Forwarded-For`, who the client is. Behind a proxy every tablet arrives from the
//! proxy's address, so the per-client limits (the wrong-token lockout) and their log lines need
//! the address the proxy saw. The header is believed only from a listed peer, and only as far as
//! the listed hops go: walking it from the right (the hop the proxy itself added), the client is
//! the first address that is not a trusted proxy, so a client cannot choose its address by
//! sending a header of its own (the proxy appends to it; the forged part stays on the left).
//! Empty by default: the header is then ignored and the peer address is the client.

use serde::{Deserialize, Serialize};
use std::net::IpAddr;
use std::str::FromStr;

/// The header a proxy puts the client's address in (de facto standard; nginx
/// `$proxy_add_x_forwarded_for`, HAProxy `option forwardfor`, Envoy append to it).
pub const FORWARDED_FOR: &str = "x-forwarded-for";

/// A bad `trusted_proxies` entry.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ProxyError {
    /// Not an IP address, nor an address with a prefix length.
    #[error(
        "trusted_proxies: {0:?} is not an IP address or ADDRESS/PREFIX (e.g. 10.0.0.5, 10.0.0.0/24, fd00::/8)"
    )]
    NotAnAddress(String),
    /// A prefix length longer than the address.
    #[error("trusted_proxies: the prefix length of {entry:?} must be 0 to {max}")]
    PrefixTooLong {
        /// The entry as given.
        entry: String,
        /// 32 for IPv4, 128 for IPv6.
        max: u8,
    },
}

/// One trusted address or network (`10.0.0.5`, `10.0.0.0/24`, `fd00::/8`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ProxyNet {
    addr: IpAddr,
    prefix: u8,
}

impl ProxyNet {
    /// Whether `ip` is in this network (an IPv4-mapped IPv6 address counts as its IPv4 one).
    pub fn contains(&self, ip: IpAddr) -> bool {
        match (self.addr, canonical(ip)) {
            (IpAddr::V4(net), IpAddr::V4(ip)) => {
                let mask = u32::MAX
                    .checked_shl(32 - u32::from(self.prefix))
                    .unwrap_or(0);
                u32::from(net) & mask == u32::from(ip) & mask
            }
            (IpAddr::V6(net), IpAddr::V6(ip)) => {
                let mask = u128::MAX
                    .checked_shl(128 - u32::from(self.prefix))
                    .unwrap_or(0);
                u128::from(net) & mask == u128::from(ip) & mask
            }
            _ => false,
        }
    }
}

/// IPv4-mapped IPv6 (`::ffff:10.0.0.5`, what a dual-stack socket reports) as IPv4.
fn canonical(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(ip, IpAddr::V4),
        v4 => v4,
    }
}

impl FromStr for ProxyNet {
    type Err = ProxyError;

    fn from_str(s: &str) -> Result<Self, ProxyError> {
        let entry = s.trim();
        let bad = || ProxyError::NotAnAddress(s.to_string());
        let (addr, prefix) = match entry.split_once('/') {
            Some((a, p)) => (
                a.parse::<IpAddr>().map_err(|_| bad())?,
                Some(p.parse::<u8>().map_err(|_| bad())?),
            ),
            None => (entry.parse::<IpAddr>().map_err(|_| bad())?, None),
        };
        let addr = canonical(addr);
        let max = if addr.is_ipv4() { 32 } else { 128 };
        let prefix = prefix.unwrap_or(max);
        if prefix > max {
            return Err(ProxyError::PrefixTooLong {
                entry: s.to_string(),
                max,
            });
        }
        Ok(Self { addr, prefix })
    }
}

impl std::fmt::Display for ProxyNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let full = if self.addr.is_ipv4() { 32 } else { 128 };
        if self.prefix == full {
            write!(f, "{}", self.addr)
        } else {
            write!(f, "{}/{}", self.addr, self.prefix)
        }
    }
}

impl Serialize for ProxyNet {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for ProxyNet {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// The proxies whose `X-Forwarded-For` is believed; none by default.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TrustedProxies(Vec<ProxyNet>);

impl TrustedProxies {
    /// These networks.
    pub fn new(nets: Vec<ProxyNet>) -> Self {
        Self(nets)
    }

    /// The listed networks.
    pub fn nets(&self) -> &[ProxyNet] {
        &self.0
    }

    fn trusts(&self, ip: IpAddr) -> bool {
        self.0.iter().any(|n| n.contains(ip))
    }

    /// The client's address for a request from `peer` carrying these `X-Forwarded-For` values
    /// (each header line in order; `None` for one that is not text). From an untrusted peer:
    /// the peer. From a trusted one: walking the hops from the right, the first that is not a
    /// trusted proxy; when a hop cannot be read, or every hop is trusted, the last address that
    /// could be vouched for (the leftmost trusted one read).
    pub fn client<'a>(
        &self,
        peer: IpAddr,
        forwarded_for: impl IntoIterator<Item = Option<&'a str>>,
    ) -> IpAddr {
        let peer = canonical(peer);
        if !self.trusts(peer) {
            return peer;
        }
        let lines: Vec<Option<&str>> = forwarded_for.into_iter().collect();
        let mut client = peer;
        for line in lines.iter().rev() {
            let Some(line) = line else { return client };
            for hop in line.rsplit(',') {
                match parse_hop(hop) {
                    Some(ip) if self.trusts(ip) => client = ip,
                    Some(ip) => return ip,
                    None => return client,
                }
            }
        }
        client
    }
}

/// One `X-Forwarded-For` hop: an address, perhaps with a port (`1.2.3.4:5678`, `[::1]:5678`).
fn parse_hop(hop: &str) -> Option<IpAddr> {
    let hop = hop.trim();
    if let Ok(ip) = hop.parse::<IpAddr>() {
        return Some(canonical(ip));
    }
    hop.parse::<std::net::SocketAddr>()
        .ok()
        .map(|a| canonical(a.ip()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn proxies(list: &[&str]) -> TrustedProxies {
        TrustedProxies::new(list.iter().map(|s| s.parse().unwrap()).collect())
    }

    fn ip(s: &str) -> IpAddr {
        s.parse().unwrap()
    }

    #[test]
    fn an_untrusted_peer_is_the_client_whatever_it_says() {
        let p = proxies(&["10.0.0.5"]);
        assert_eq!(
            p.client(ip("192.0.2.7"), [Some("198.51.100.1")]),
            ip("192.0.2.7")
        );
        assert_eq!(
            TrustedProxies::default().client(ip("127.0.0.1"), [Some("198.51.100.1")]),
            ip("127.0.0.1")
        );
    }

    #[test]
    fn behind_trusted_proxies_the_rightmost_untrusted_hop_is_the_client() {
        let p = proxies(&["10.0.0.0/24", "fd00::/8"]);
        // A forged leftmost value is never reached.
        assert_eq!(
            p.client(ip("10.0.0.5"), [Some("6.6.6.6, 198.51.100.1")]),
            ip("198.51.100.1")
        );
        // Two proxies in a row, over two header lines, with ports and IPv6.
        assert_eq!(
            p.client(
                ip("10.0.0.5"),
                [Some("[2001:db8::1]:4711"), Some("10.0.0.9")]
            ),
            ip("2001:db8::1")
        );
        assert_eq!(
            p.client(ip("::ffff:10.0.0.5"), [Some("198.51.100.1:80")]),
            ip("198.51.100.1")
        );
        // No header, or only proxies: the last proxy that could be vouched for.
        assert_eq!(p.client(ip("10.0.0.5"), []), ip("10.0.0.5"));
        assert_eq!(p.client(ip("10.0.0.5"), [Some("10.0.0.7")]), ip("10.0.0.7"));
        // An unreadable hop stops the walk at what was vouched for.
        assert_eq!(
            p.client(ip("10.0.0.5"), [Some("198.51.100.1, garbage")]),
            ip("10.0.0.5")
        );
        assert_eq!(
            p.client(ip("10.0.0.5"), [Some("198.51.100.1"), None]),
            ip("10.0.0.5")
        );
    }

    #[test]
    fn entries_are_addresses_or_networks_and_bad_ones_are_named() {
        assert!(proxies(&["0.0.0.0/0"]).trusts(ip("203.0.113.9")));
        assert!(!proxies(&["10.0.0.0/8"]).trusts(ip("11.0.0.1")));
        assert!(proxies(&["::1"]).trusts(ip("::1")));
        assert!(!proxies(&["::1"]).trusts(ip("127.0.0.1")));
        assert_eq!(
            "10.0.0.0/33".parse::<ProxyNet>(),
            Err(ProxyError::PrefixTooLong {
                entry: "10.0.0.0/33".into(),
                max: 32
            })
        );
        let e = "proxy.example".parse::<ProxyNet>().unwrap_err();
        assert!(e.to_string().contains("trusted_proxies"), "{e}");
        assert!(e.to_string().contains("proxy.example"), "{e}");
        assert_eq!(
            "10.0.0.0/24".parse::<ProxyNet>().unwrap().to_string(),
            "10.0.0.0/24"
        );
        assert_eq!(
            "10.0.0.1".parse::<ProxyNet>().unwrap().to_string(),
            "10.0.0.1"
        );
    }
}
