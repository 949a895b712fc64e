//! Domains: one deployment spread over several hosts.
//!
//! A domain is one host: its own iceoryx2 prefix and root path, its sensor-nodes, a link
//! emulator for the links `j -> i` that END on it (receiver `i` local), and a bridge that
//! carries over Zenoh every sample whose receiver is on another domain ([`super::bridge`], cargo
//! feature `zenoh`). The supervisor lives on one domain. Nothing in shared memory is shared
//! between domains.
//!
//! The filter maths does not change: sensor `i` still takes stamp `m` of neighbour `j` at its
//! step `m + tau_ij + 1` (eq. 12 with the erratum of docs/design.md §3), released by the receiving domain's
//! emulator by time stamp, so the network between hosts adds no delay to the estimates and a
//! lock-step run is byte-identical to `simulate --trials 1` for any placement.
//!
//! This module is the deployment file (TOML, unknown fields rejected), the placement of the
//! sensors, and the service table of one domain ([`domain_spec`]): the same services as one
//! host, with the port counts of the processes that live on the domain.

use std::collections::BTreeSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::payload::EMULATOR_ID;
use super::services::{ServiceKind, ServiceSpec, SPARE_NODES};
use super::IpcError;

/// A deployment file (`launch --deployment FILE --host NAME`), see `ipc_config/deployment.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeploymentFile {
    /// Name of the run, the second segment of every key expression (`delaytrack/<run>/...`):
    /// letters, digits, `-` and `_`.
    pub run: String,
    /// The host whose domain runs the supervisor.
    pub supervisor: String,
    /// Every host of the run, in order (`[[host]]` tables).
    #[serde(rename = "host")]
    pub hosts: Vec<HostEntry>,
}

/// One `[[host]]` of a deployment file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HostEntry {
    /// Host name (unique in the file; the name given to `--host`).
    pub name: String,
    /// The sensors (0-based ids) whose sensor-nodes run on this host.
    pub sensors: Vec<usize>,
    /// Zenoh endpoints this host's bridge listens on, e.g. `tcp/192.0.2.10:7447`.
    pub listen: Vec<String>,
    /// Endpoints it connects to (default: the `listen` endpoints of every host listed before
    /// it, so the hosts form a full mesh).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub connect: Option<Vec<String>>,
}

/// One domain of a run, as every process of that domain sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Domain {
    pub run: String,
    /// Position of this host in the file.
    pub index: usize,
    /// Host names, in the order of the file.
    pub hosts: Vec<String>,
    /// Domain of each sensor.
    pub owner: Vec<usize>,
    /// Domain of the supervisor.
    pub supervisor: usize,
    /// Zenoh endpoints of this domain's bridge.
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

impl Domain {
    /// Number of domains `K`.
    pub fn k(&self) -> usize {
        self.hosts.len()
    }

    pub fn name(&self) -> &str {
        &self.hosts[self.index]
    }

    /// Whether sensor `i` runs on this domain.
    pub fn local(&self, i: usize) -> bool {
        self.owner[i] == self.index
    }

    /// The sensors of this domain, ascending.
    pub fn sensors(&self) -> Vec<usize> {
        (0..self.owner.len()).filter(|&i| self.local(i)).collect()
    }

    pub fn has_supervisor(&self) -> bool {
        self.supervisor == self.index
    }

    /// `domain NAME (host NAME)`, for messages.
    pub fn describe(d: usize, hosts: &[String]) -> String {
        format!("domain {d} (host {})", hosts.get(d).map(String::as_str).unwrap_or("?"))
    }
}

/// Sender id of domain `d`'s link emulator in its reports (`EMULATOR_ID - d`; domain 0 and a
/// one-host launch use [`EMULATOR_ID`] itself).
pub fn emulator_id(d: usize) -> u32 {
    EMULATOR_ID - d as u32
}

impl DeploymentFile {
    /// Reads and checks a deployment file for a scenario of `n` sensors. Every error names the
    /// file and the field (an input error, exit 2).
    pub fn load(path: &Path, n: usize) -> Result<Self, IpcError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| IpcError::Input(format!("--deployment {}: {e}", path.display())))?;
        let f: DeploymentFile = toml::from_str(&text)
            .map_err(|e| IpcError::Input(format!("--deployment {}: {}", path.display(), e.to_string().trim_end())))?;
        f.check(n).map_err(|e| IpcError::Input(format!("--deployment {}: {e}", path.display())))?;
        Ok(f)
    }

    /// The file's consistency: unique host names, the supervisor a host, every sensor of the
    /// scenario on exactly one host, endpoints `tcp/HOST:PORT`, a run name usable in a key
    /// expression.
    pub fn check(&self, n: usize) -> Result<(), String> {
        if self.run.is_empty() || !self.run.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            return Err(format!("field `run`: {:?} must be letters, digits, - or _", self.run));
        }
        if self.hosts.is_empty() {
            return Err("field `host`: no [[host]] table".into());
        }
        let mut names = BTreeSet::new();
        let mut seen: Vec<Option<usize>> = vec![None; n];
        for (d, h) in self.hosts.iter().enumerate() {
            if h.name.is_empty() || !names.insert(h.name.as_str()) {
                return Err(format!("field `host.name`: {:?} is empty or not unique", h.name));
            }
            if h.listen.is_empty() {
                return Err(format!("field `host.listen` of host {}: at least one endpoint", h.name));
            }
            for e in h.listen.iter().chain(h.connect.iter().flatten()) {
                check_endpoint(e).map_err(|m| format!("field `host.listen`/`host.connect` of host {}: {m}", h.name))?;
            }
            for &i in &h.sensors {
                if i >= n {
                    return Err(format!(
                        "field `host.sensors` of host {}: sensor {i}, the scenario has {n} (0..{})",
                        h.name,
                        n.saturating_sub(1)
                    ));
                }
                if let Some(o) = seen[i] {
                    return Err(format!(
                        "field `host.sensors`: sensor {i} is on host {} and on host {}",
                        self.hosts[o].name, h.name
                    ));
                }
                seen[i] = Some(d);
            }
        }
        if let Some(i) = seen.iter().position(Option::is_none) {
            return Err(format!("field `host.sensors`: sensor {i} is on no host"));
        }
        if !names.contains(self.supervisor.as_str()) {
            return Err(format!("field `supervisor`: {:?} is not a host of the file", self.supervisor));
        }
        Ok(())
    }

    /// The domain of host `name`.
    pub fn domain(&self, name: &str) -> Result<Domain, IpcError> {
        let index = self.hosts.iter().position(|h| h.name == name).ok_or_else(|| {
            let all: Vec<&str> = self.hosts.iter().map(|h| h.name.as_str()).collect();
            IpcError::Input(format!("--host {name}: not a host of the deployment file ({})", all.join(", ")))
        })?;
        let n = self.hosts.iter().map(|h| h.sensors.len()).sum();
        let mut owner = vec![0; n];
        for (d, h) in self.hosts.iter().enumerate() {
            for &i in &h.sensors {
                owner[i] = d;
            }
        }
        let me = &self.hosts[index];
        let connect = match &me.connect {
            Some(c) => c.clone(),
            None => self.hosts[..index].iter().flat_map(|h| h.listen.iter().cloned()).collect(),
        };
        Ok(Domain {
            run: self.run.clone(),
            index,
            hosts: self.hosts.iter().map(|h| h.name.clone()).collect(),
            owner,
            supervisor: self.hosts.iter().position(|h| h.name == self.supervisor).unwrap_or(0),
            listen: me.listen.clone(),
            connect,
        })
    }

    /// The file of a `launch --hosts K` run on this machine: hosts `h0 .. h<K-1>`, sensor `i` on
    /// host `placement[i]`, host `d` listening on `tcp/127.0.0.1:<ports[d]>`, the supervisor on
    /// `h0`.
    pub fn local(run: &str, placement: &[usize], ports: &[u16]) -> Self {
        let hosts = ports
            .iter()
            .enumerate()
            .map(|(d, p)| HostEntry {
                name: format!("h{d}"),
                sensors: (0..placement.len()).filter(|&i| placement[i] == d).collect(),
                listen: vec![format!("tcp/127.0.0.1:{p}")],
                connect: None,
            })
            .collect();
        DeploymentFile { run: run.to_string(), supervisor: "h0".into(), hosts }
    }
}

fn check_endpoint(e: &str) -> Result<(), String> {
    let Some(addr) = e.strip_prefix("tcp/") else {
        return Err(format!("{e:?}: only tcp/HOST:PORT endpoints (the build has Zenoh's TCP transport only)"));
    };
    let addr = addr.split('#').next().unwrap_or(addr);
    match addr.rsplit_once(':') {
        Some((h, p)) if !h.is_empty() && p.parse::<u16>().is_ok() => Ok(()),
        _ => Err(format!("{e:?}: expected tcp/HOST:PORT")),
    }
}

/// `--placement 0,0,1,1`: the domain of each sensor (`n` entries, each below `k`, every domain
/// used); without it, round-robin (`i mod k`).
pub fn placement(spec: Option<&str>, n: usize, k: usize) -> Result<Vec<usize>, IpcError> {
    if k == 0 || k > n {
        return Err(IpcError::Input(format!("--hosts {k}: between 1 and the number of sensors ({n})")));
    }
    let p: Vec<usize> =
        match spec {
            None => (0..n).map(|i| i % k).collect(),
            Some(s) => s.split(',').map(|t| t.trim().parse::<usize>()).collect::<Result<_, _>>().map_err(|e| {
                IpcError::Input(format!("--placement {s}: {e} (a comma-separated list of domain numbers)"))
            })?,
        };
    if p.len() != n {
        return Err(IpcError::Input(format!("--placement: {} entries, the scenario has {n} sensors", p.len())));
    }
    if let Some(i) = p.iter().position(|&d| d >= k) {
        return Err(IpcError::Input(format!("--placement: sensor {i} on domain {}, --hosts is {k}", p[i])));
    }
    if let Some(d) = (0..k).find(|d| !p.contains(d)) {
        return Err(IpcError::Input(format!("--placement: domain {d} has no sensor")));
    }
    Ok(p)
}

/// The service table of domain `dom` for a scenario of `n` sensors: [`ServiceSpec::of`] with the
/// port counts of the processes on this domain (`s` sensor-nodes, the link emulator, the bridge
/// and, on the supervisor's domain, the supervisor). The bridge publishes what arrives from
/// other domains (beacons on the other domains, remote estimates everywhere) and subscribes to
/// what leaves (the beacons on the supervisor's domain, the local estimates, the reports on the
/// other domains). Queue lengths are those of one host, so the lock-step look-ahead is the same.
pub fn domain_spec(kind: ServiceKind, n: usize, dom: &Domain) -> ServiceSpec {
    let s = dom.sensors().len();
    let sup = dom.has_supervisor() as usize;
    let base = ServiceSpec::of(kind, n);
    let (publishers, subscribers) = match kind {
        // supervisor (or the bridge) -> nodes, emulator and, on the supervisor's domain, the bridge
        ServiceKind::Beacon => (1, s + 1 + sup),
        // nodes and the bridge -> emulator, bridge, supervisor
        ServiceKind::Estimate => (s + 1, 2 + sup),
        ServiceKind::Link(_) => (1, 1),
        // nodes, emulator (and the bridge on the supervisor's domain) -> supervisor or bridge
        ServiceKind::Report => (s + 1 + sup, 1),
        // supervisor -> observers and, on its domain, the bridge (which relays the monitor to
        // the other domains); elsewhere the bridge -> observers
        ServiceKind::Monitor => (base.publishers, base.subscribers + sup),
    };
    let own_subscribers = if kind == ServiceKind::Monitor { 0 } else { subscribers };
    // nodes, emulator, bridge, supervisor, launcher
    let nodes = s + 4 + SPARE_NODES;
    ServiceSpec { publishers, subscribers, own_subscribers, nodes, ..base }
}

/// The services of domain `dom` (the monitor on every domain: the bridges carry it from the
/// supervisor's), the beacon sized for `values` measurement values per step.
pub fn domain_specs(n: usize, values: usize, dom: &Domain) -> Vec<ServiceSpec> {
    let beacon = domain_spec(ServiceKind::Beacon, n, dom).with_values(values);
    let mut v = vec![beacon, domain_spec(ServiceKind::Estimate, n, dom)];
    v.extend(dom.sensors().into_iter().map(|i| domain_spec(ServiceKind::Link(i), n, dom)));
    v.push(domain_spec(ServiceKind::Report, n, dom));
    v.push(domain_spec(ServiceKind::Monitor, n, dom));
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file() -> DeploymentFile {
        DeploymentFile::local("r1", &[0, 1, 0, 1, 2, 2], &[7001, 7002, 7003])
    }

    /// The generated file of `--hosts 3`: each host its sensors, the supervisor on h0, each host
    /// connecting to the hosts before it (a full mesh), and it round-trips through TOML.
    #[test]
    fn local_file_places_sensors_and_meshes_the_hosts() {
        let f = file();
        f.check(6).unwrap();
        let d1 = f.domain("h1").unwrap();
        assert_eq!(d1.sensors(), vec![1, 3]);
        assert!(!d1.has_supervisor());
        assert_eq!(d1.connect, vec!["tcp/127.0.0.1:7001"]);
        let d2 = f.domain("h2").unwrap();
        assert_eq!(d2.connect, vec!["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]);
        assert!(f.domain("h0").unwrap().has_supervisor());
        let back: DeploymentFile = toml::from_str(&toml::to_string(&f).unwrap()).unwrap();
        assert_eq!(back, f);
    }

    /// Bad files: an unknown field, a sensor twice or nowhere, a supervisor that is no host, a
    /// non-TCP endpoint; each message names the field.
    #[test]
    fn bad_files_name_the_field() {
        let text = toml::to_string(&file()).unwrap();
        let unknown = text.replacen("[[host]]", "[[host]]\nport = 3", 1);
        let e = toml::from_str::<DeploymentFile>(&unknown).unwrap_err().to_string();
        assert!(e.contains("unknown field `port`"), "{e}");
        let mut f = file();
        f.hosts[1].sensors.push(0);
        assert!(f.check(6).unwrap_err().contains("sensor 0 is on host h0 and on host h1"));
        let mut f = file();
        f.hosts[2].sensors.clear();
        assert!(f.check(6).unwrap_err().contains("sensor 4 is on no host"));
        let mut f = file();
        f.supervisor = "nope".into();
        assert!(f.check(6).unwrap_err().contains("field `supervisor`"));
        let mut f = file();
        f.hosts[0].listen = vec!["udp/127.0.0.1:1".into()];
        assert!(f.check(6).unwrap_err().contains("host.listen"));
        assert!(f.domain("h9").is_err());
    }

    /// Round-robin by default; an explicit placement must list every sensor, stay below K and use
    /// every domain.
    #[test]
    fn placement_round_robin_and_checks() {
        assert_eq!(placement(None, 6, 2).unwrap(), vec![0, 1, 0, 1, 0, 1]);
        assert_eq!(placement(Some("0,0,0,1,1,1"), 6, 2).unwrap(), vec![0, 0, 0, 1, 1, 1]);
        assert!(placement(Some("0,0,0,1,1"), 6, 2).is_err());
        assert!(placement(Some("0,0,0,2,1,1"), 6, 2).is_err());
        assert!(placement(Some("0,0,0,0,0,0"), 6, 2).is_err());
        assert!(placement(None, 6, 7).is_err());
    }

    /// The port counts of a domain add up, over the domains, to every process of the run: each
    /// sensor publishes estimates on exactly one domain, and every domain but the supervisor's
    /// gets its beacons from its bridge.
    #[test]
    fn domain_tables_count_the_local_processes() {
        let f = file();
        let doms: Vec<Domain> = (0..3).map(|d| f.domain(&format!("h{d}")).unwrap()).collect();
        let est: usize = doms.iter().map(|d| domain_spec(ServiceKind::Estimate, 6, d).publishers - 1).sum();
        assert_eq!(est, 6);
        let beacon_subs: usize = doms.iter().map(|d| domain_spec(ServiceKind::Beacon, 6, d).subscribers).sum();
        // every node, every emulator, and the supervisor domain's bridge
        assert_eq!(beacon_subs, 6 + 3 + 1);
        assert_eq!(domain_specs(6, 12, &doms[0]).len(), 2 + 2 + 2);
        assert_eq!(domain_specs(6, 12, &doms[1]).len(), 2 + 2 + 2, "the monitor on every domain");
        // observers' slots everywhere, and the supervisor domain's bridge besides them
        let monitor_subs: Vec<usize> =
            doms.iter().map(|d| domain_spec(ServiceKind::Monitor, 6, d).subscribers).collect();
        let m = crate::deploy::services::MONITOR_SUBSCRIBERS;
        assert_eq!(monitor_subs, vec![m + 1, m, m]);
        assert_eq!(emulator_id(0), EMULATOR_ID);
    }
}
