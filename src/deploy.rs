//! Securing a fleet with zenoh's own protections: `terrainmesh deploy acl --fleet fleet.toml`
//! writes a certificate authority, the router's TLS certificate, one credential per client
//! (user/password, and a client certificate with `mutual_tls`), zenoh configuration files
//! (zenoh's JSON5) for the router and every role, the router's access-control policy, and
//! the merger's HTTP bearer tokens.
//!
//! The roles ([`role_table`]) give every client only the zenoh messages its part of the
//! graph needs, on the keys of [`terrainmesh_proto::keys`]; the router denies everything
//! else. A drone can only send keyframes under its own id (and, when listed, its maps); a
//! drone's or viewer's credentials cannot pose as a worker, publish a mesh, or receive any
//! keyframe. Run it again with a longer fleet list: the authority, the router certificate
//! and every existing password and token are kept, new entries get new ones.

use anyhow::{Context, Result, bail};
use serde::Deserialize;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use terrainmesh_proto::keys;

/// `fleet.toml`: who may connect.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fleet {
    /// Endpoints the router listens on.
    #[serde(default = "default_listen")]
    pub listen: Vec<String>,
    /// Endpoints clients connect to.
    #[serde(default = "default_connect")]
    pub connect: Vec<String>,
    /// Names (DNS names or IP addresses) clients use to reach the router: the subject
    /// alternative names of its certificate, checked by every client.
    #[serde(default = "default_router_names")]
    pub router_names: Vec<String>,
    /// Clients also present a certificate of this authority (zenoh's `enable_mtls`); the
    /// access-control subjects then require both the certificate's common name and the
    /// password.
    #[serde(default)]
    pub mutual_tls: bool,
    /// Where the generated folder will be found at run time (the router's password
    /// dictionary is read from there), default: the output folder's absolute path.
    #[serde(default)]
    pub installed_at: Option<PathBuf>,
    /// Largest zenoh message the router and clients reassemble, bytes (zenoh's default
    /// is 1 GiB); larger ones are dropped before any service sees them.
    #[serde(default = "default_max_message_bytes")]
    pub max_message_bytes: u64,
    #[serde(default)]
    pub drones: Vec<DroneEntry>,
    #[serde(default)]
    pub viewers: Vec<ViewerEntry>,
}

/// A drone of the fleet.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DroneEntry {
    /// The drone id of its keyframe keys (also its zenoh user name).
    pub id: String,
    /// Maps it may send keyframes into (empty: any map).
    #[serde(default)]
    pub maps: Vec<String>,
}

/// A ground station or tool reading maps: an HTTP bearer token for the merger's API and a
/// zenoh credential that can only subscribe to map updates and ingest's status.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewerEntry {
    pub id: String,
    /// Maps it may read (empty: every map).
    #[serde(default)]
    pub maps: Vec<String>,
    /// It may also delete those maps (`DELETE /maps/{map}`).
    #[serde(default)]
    pub admin: bool,
}

fn default_listen() -> Vec<String> {
    vec!["tls/0.0.0.0:7447".into()]
}
fn default_connect() -> Vec<String> {
    vec!["tls/localhost:7447".into()]
}
fn default_router_names() -> Vec<String> {
    vec!["localhost".into(), "127.0.0.1".into(), "router".into()]
}
fn default_max_message_bytes() -> u64 {
    // Twice ingest's default keyframe limit: room for the protobuf framing, nothing more.
    2 * terrainmesh_proto::codec::KeyframeLimits::default().max_payload_bytes as u64
}

/// The service roles, one credential each (every worker of a pool shares `worker`).
pub const SERVICE_ROLES: [&str; 3] = ["ingest", "merger", "worker"];

/// One grant of a role: these zenoh messages, in this direction at the router, on these
/// keys.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grant {
    /// What it is for, in words.
    pub purpose: &'static str,
    /// zenoh ACL message kinds (`put`, `query`, `declare_subscriber`, ...).
    pub messages: &'static [&'static str],
    /// `ingress` (the client sends it to the router) or `egress` (the router delivers it
    /// to the client).
    pub flow: &'static str,
    pub key_exprs: Vec<String>,
}

fn grant(
    purpose: &'static str,
    messages: &'static [&'static str],
    flow: &'static str,
    key_exprs: Vec<String>,
) -> Grant {
    Grant {
        purpose,
        messages,
        flow,
        key_exprs,
    }
}

fn k(s: &str) -> Vec<String> {
    vec![s.to_owned()]
}

/// A role's grants. `drone` and `viewer` take the entry's id and maps; the services ignore
/// them.
pub fn grants(role: &str, id: &str, maps: &[String]) -> Result<Vec<Grant>> {
    let per_map = |f: &dyn Fn(&str) -> String| -> Vec<String> {
        if maps.is_empty() {
            vec![f("*")]
        } else {
            maps.iter().map(|m| f(m)).collect()
        }
    };
    Ok(match role {
        "drone" => {
            let own = per_map(&|m| format!("{}/keyframes/{m}/{id}", keys::ROOT));
            vec![
                grant("send its keyframes", &["query"], "ingress", own.clone()),
                grant("ingest's verdicts", &["reply"], "egress", own),
                grant(
                    "ask whether ingest is up",
                    &["liveliness_query"],
                    "ingress",
                    k(keys::INGEST_ALIVE),
                ),
                grant(
                    "ingest's liveliness",
                    &["liveliness_token"],
                    "egress",
                    k(keys::INGEST_ALIVE),
                ),
            ]
        }
        "viewer" => {
            let updates = per_map(&|m| format!("{}/maps/{m}/updates", keys::ROOT));
            vec![
                grant(
                    "follow its maps",
                    &["declare_subscriber"],
                    "ingress",
                    [updates.clone(), k(keys::INGEST_STATUS)].concat(),
                ),
                grant(
                    "map updates, ingest status",
                    &["put"],
                    "egress",
                    [updates, k(keys::INGEST_STATUS)].concat(),
                ),
            ]
        }
        "ingest" => vec![
            grant(
                "answer drones",
                &["declare_queryable", "reply"],
                "ingress",
                k(keys::KEYFRAMES_ALL),
            ),
            grant(
                "tell drones it is up",
                &["liveliness_token"],
                "ingress",
                k(keys::INGEST_ALIVE),
            ),
            grant(
                "drones' keyframes",
                &["query"],
                "egress",
                k(keys::KEYFRAMES_ALL),
            ),
            grant(
                "learn the live workers",
                &["declare_liveliness_subscriber", "liveliness_query"],
                "ingress",
                k(keys::WORKERS_ALL),
            ),
            grant(
                "worker tokens",
                &["liveliness_token"],
                "egress",
                k(keys::WORKERS_ALL),
            ),
            grant(
                "dispatch work",
                &["query"],
                "ingress",
                k(&keys::worker_queue("*")),
            ),
            grant(
                "workers' answers",
                &["reply"],
                "egress",
                k(&keys::worker_queue("*")),
            ),
            grant(
                "publish failures and status",
                &["put"],
                "ingress",
                vec![keys::MESHES_ALL.into(), keys::INGEST_STATUS.into()],
            ),
            grant(
                "ask the merger's watermarks",
                &["query"],
                "ingress",
                k(keys::MAP_STATES_ALL),
            ),
            grant(
                "the merger's watermarks",
                &["reply"],
                "egress",
                k(keys::MAP_STATES_ALL),
            ),
            grant(
                "follow watermarks and repairs",
                &["declare_subscriber"],
                "ingress",
                vec![keys::MAP_UPDATES_ALL.into(), keys::REPAIRS_ALL.into()],
            ),
            grant(
                "watermarks and repairs",
                &["put"],
                "egress",
                vec![keys::MAP_UPDATES_ALL.into(), keys::REPAIRS_ALL.into()],
            ),
        ],
        "worker" => vec![
            grant(
                "announce itself",
                &["liveliness_token"],
                "ingress",
                k(keys::WORKERS_ALL),
            ),
            grant(
                "take work, publish meshes",
                &["declare_queryable", "reply"],
                "ingress",
                k(&keys::worker_queue("*")),
            ),
            grant(
                "ingest's jobs",
                &["query"],
                "egress",
                k(&keys::worker_queue("*")),
            ),
            grant("publish meshes", &["put"], "ingress", k(keys::MESHES_ALL)),
        ],
        "merger" => vec![
            grant(
                "the only subscriber to meshes",
                &["declare_subscriber"],
                "ingress",
                vec![keys::MESHES_ALL.into(), keys::INGEST_STATUS.into()],
            ),
            grant(
                "meshes, ingest status",
                &["put"],
                "egress",
                vec![keys::MESHES_ALL.into(), keys::INGEST_STATUS.into()],
            ),
            grant(
                "publish updates, ask repairs",
                &["put"],
                "ingress",
                vec![keys::MAP_UPDATES_ALL.into(), keys::REPAIRS_ALL.into()],
            ),
            grant(
                "serve watermarks",
                &["declare_queryable", "reply"],
                "ingress",
                k(keys::MAP_STATES_ALL),
            ),
            grant(
                "ingest's questions",
                &["query"],
                "egress",
                k(keys::MAP_STATES_ALL),
            ),
        ],
        other => bail!("no role `{other}`"),
    })
}

/// The role table of the README and `roles.md`: role, flow, messages, keys, purpose.
pub fn role_table() -> Result<String> {
    let mut out =
        String::from("| role | direction | zenoh messages | keys | for |\n|---|---|---|---|---|\n");
    for (role, id, maps) in [
        ("drone", "{drone}", &[][..]),
        ("viewer", "{viewer}", &[][..]),
        ("ingest", "", &[][..]),
        ("worker", "", &[][..]),
        ("merger", "", &[][..]),
    ] {
        for g in grants(role, id, maps)? {
            let dir = if g.flow == "ingress" {
                "sends"
            } else {
                "receives"
            };
            out.push_str(&format!(
                "| {role} | {dir} | {} | `{}` | {} |\n",
                g.messages.join(", "),
                g.key_exprs.join("`, `"),
                g.purpose
            ));
        }
    }
    out.push_str(
        "\nEverything else is denied (`default_permission: deny`), including every message \
         on keys outside `terrainmesh/v1/**`. `{drone}` is the drone's own id: a drone \
         cannot send under another drone's id, and one listed with maps only into those.\n",
    );
    Ok(out)
}

/// A generated client: its role, name (zenoh user and certificate common name), grants.
#[derive(Debug, Clone)]
pub struct Client {
    pub role: &'static str,
    pub name: String,
    pub grants: Vec<Grant>,
}

impl Fleet {
    /// Parses and checks a fleet file.
    pub fn from_toml(text: &str) -> Result<Self> {
        let fleet: Fleet = toml::from_str(text).context("fleet file")?;
        fleet.check()?;
        Ok(fleet)
    }

    fn check(&self) -> Result<()> {
        let mut names = BTreeSet::new();
        for s in SERVICE_ROLES {
            names.insert(s.to_owned());
        }
        names.insert("router".to_owned());
        let entries = self
            .drones
            .iter()
            .map(|d| (&d.id, &d.maps, "drone"))
            .chain(self.viewers.iter().map(|v| (&v.id, &v.maps, "viewer")));
        for (id, maps, role) in entries {
            if !keys::valid_id(id) {
                bail!("{role} id `{id}`: ids are 1-64 characters of [A-Za-z0-9_-]");
            }
            if !names.insert(id.clone()) {
                bail!(
                    "{role} id `{id}` is used twice or is reserved (router, ingest, merger, worker)"
                );
            }
            if let Some(m) = maps.iter().find(|m| !keys::valid_id(m)) {
                bail!("{role} `{id}`: map id `{m}`: ids are 1-64 characters of [A-Za-z0-9_-]");
            }
        }
        if self.listen.is_empty() || self.connect.is_empty() {
            bail!("`listen` and `connect` need at least one endpoint each");
        }
        for e in self.listen.iter().chain(&self.connect) {
            if !e.starts_with("tls/") {
                bail!("endpoint `{e}`: a secured fleet uses tls/ endpoints only");
            }
        }
        if self.router_names.is_empty() {
            bail!("`router_names` needs at least the name clients use to reach the router");
        }
        Ok(())
    }

    /// Every client: the three services, then drones and viewers in file order.
    pub fn clients(&self) -> Result<Vec<Client>> {
        let mut out = Vec::new();
        for role in SERVICE_ROLES {
            out.push(Client {
                role,
                name: role.to_owned(),
                grants: grants(role, "", &[])?,
            });
        }
        for d in &self.drones {
            out.push(Client {
                role: "drone",
                name: d.id.clone(),
                grants: grants("drone", &d.id, &d.maps)?,
            });
        }
        for v in &self.viewers {
            out.push(Client {
                role: "viewer",
                name: v.id.clone(),
                grants: grants("viewer", &v.id, &v.maps)?,
            });
        }
        Ok(out)
    }

    /// zenoh's `access_control` section: one rule per grant, one subject per client.
    pub fn access_control(&self) -> Result<serde_json::Value> {
        let mut rules = Vec::new();
        let mut subjects = Vec::new();
        let mut policies = Vec::new();
        for c in self.clients()? {
            let mut ids = Vec::new();
            for (i, g) in c.grants.iter().enumerate() {
                let id = format!("{}-{i}", c.name);
                rules.push(serde_json::json!({
                    "id": id,
                    "permission": "allow",
                    "flows": [g.flow],
                    "messages": g.messages,
                    "key_exprs": g.key_exprs,
                }));
                ids.push(id);
            }
            let mut subject = serde_json::json!({ "id": c.name, "usernames": [c.name] });
            if self.mutual_tls {
                subject["cert_common_names"] = serde_json::json!([c.name]);
            }
            subjects.push(subject);
            policies.push(serde_json::json!({ "rules": ids, "subjects": [c.name] }));
        }
        Ok(serde_json::json!({
            "enabled": true,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        }))
    }
}

/// The zenoh key of a router file's password dictionary.
const DICTIONARY_KEY: &str = "transport/auth/usrpwd/dictionary_file";

/// A router configuration `file` as found at run time. `deploy acl` writes the path its
/// password dictionary will have where the folder is installed (the fleet's `installed_at`,
/// or `--installed-at`); run from where the folder is instead (`run --secure DIR`, `router
/// --zenoh-config DIR/router.json5`), the file's own folder holds it: the configuration
/// then takes that one (logged). Neither there: an error naming both paths and the fix.
pub fn router_config_as_found(
    config: terrainmesh_runtime::ZenohConfig,
) -> Result<terrainmesh_runtime::ZenohConfig> {
    let Some(file) = config.file.clone() else {
        return Ok(config);
    };
    let zenoh = zenoh::Config::from_file(&file)
        .map_err(|e| anyhow::anyhow!("zenoh configuration {}: {e}", file.display()))?;
    let Ok(named) = zenoh.get_json(DICTIONARY_KEY) else {
        return Ok(config);
    };
    let Ok(Some(named)) = serde_json::from_str::<Option<PathBuf>>(&named) else {
        return Ok(config);
    };
    if named.is_file() {
        return Ok(config);
    }
    let beside = file
        .parent()
        .unwrap_or_else(|| Path::new("."))
        .join(named.file_name().unwrap_or_else(|| "users.txt".as_ref()));
    if !beside.is_file() {
        bail!(
            "{} names the password file {} ({DICTIONARY_KEY}), which does not exist, and {} \
             is not there either: run `terrainmesh deploy acl --fleet FLEET --out DIR \
             --installed-at DIR` with DIR where the folder is at run time",
            file.display(),
            named.display(),
            beside.display()
        );
    }
    tracing::info!(
        "{} names the password file {} (the fleet's installed_at), which is not on this \
         machine; using {} beside it",
        file.display(),
        named.display(),
        beside.display()
    );
    Ok(config.with_override(DICTIONARY_KEY, serde_json::to_string(&beside)?))
}

/// What `deploy acl` wrote.
#[derive(Debug, Clone)]
pub struct Generated {
    pub dir: PathBuf,
    /// The router's zenoh configuration.
    pub router: PathBuf,
    /// Each client's zenoh configuration, by name (`ingest`, `merger`, `worker`, drone
    /// and viewer ids).
    pub clients: BTreeMap<String, PathBuf>,
    /// The merger's bearer tokens (`--http-tokens`).
    pub http_tokens: PathBuf,
    /// Names that got a new password this run (the others kept theirs).
    pub new_credentials: Vec<String>,
}

fn random_hex(bytes: usize) -> Result<String> {
    let mut b = vec![0u8; bytes];
    getrandom::fill(&mut b).map_err(|e| anyhow::anyhow!("operating system randomness: {e}"))?;
    Ok(b.iter().map(|x| format!("{x:02x}")).collect())
}

/// Writes a secret (created readable by its owner only).
fn write_secret(path: &Path, text: &str) -> Result<()> {
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o600);
    }
    let mut f = o
        .open(path)
        .with_context(|| format!("writing {}", path.display()))?;
    use std::io::Write;
    f.write_all(text.as_bytes())
        .and_then(|()| f.sync_all())
        .with_context(|| format!("writing {}", path.display()))
}

fn write_public(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// `user:password` lines of an existing dictionary.
fn read_pairs(path: &Path, sep: char) -> Result<BTreeMap<String, String>> {
    let mut out = BTreeMap::new();
    if !path.exists() {
        return Ok(out);
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let Some((a, b)) = line.split_once(sep) else {
            bail!("{}:{}: expected NAME{sep}SECRET", path.display(), n + 1);
        };
        out.insert(a.trim().to_owned(), b.trim().to_owned());
    }
    Ok(out)
}

fn ca_params() -> Result<rcgen::CertificateParams> {
    let mut p = rcgen::CertificateParams::new(Vec::<String>::new())?;
    p.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    p.distinguished_name
        .push(rcgen::DnType::CommonName, "terrainmesh fleet CA");
    p.key_usages = vec![
        rcgen::KeyUsagePurpose::KeyCertSign,
        rcgen::KeyUsagePurpose::CrlSign,
    ];
    Ok(p)
}

fn leaf(
    issuer: &rcgen::Issuer<'_, rcgen::KeyPair>,
    names: &[String],
    common_name: &str,
    usage: rcgen::ExtendedKeyUsagePurpose,
) -> Result<(String, String)> {
    let key = rcgen::KeyPair::generate()?;
    let mut p = rcgen::CertificateParams::new(names.to_vec())?;
    p.distinguished_name
        .push(rcgen::DnType::CommonName, common_name);
    p.extended_key_usages = vec![usage];
    let cert = p.signed_by(&key, issuer)?;
    Ok((cert.pem(), key.serialize_pem()))
}

fn b64(s: &str) -> String {
    use base64::Engine;
    base64::engine::general_purpose::STANDARD.encode(s)
}

/// Writes everything for `fleet` into `dir` (created), keeping the authority and the
/// secrets of an earlier run there.
pub fn generate(fleet: &Fleet, dir: &Path) -> Result<Generated> {
    fleet.check()?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
            .with_context(|| format!("making {} private", dir.display()))?;
    }
    let dir = dir
        .canonicalize()
        .with_context(|| format!("{}", dir.display()))?;
    let installed = fleet.installed_at.clone().unwrap_or_else(|| dir.clone());

    // The authority: kept when there is one.
    let (ca_key_path, ca_path) = (dir.join("ca-key.pem"), dir.join("ca.pem"));
    let ca_key = if ca_key_path.exists() && ca_path.exists() {
        let pem = std::fs::read_to_string(&ca_key_path)?;
        rcgen::KeyPair::from_pem(&pem).context("ca-key.pem")?
    } else {
        let key = rcgen::KeyPair::generate()?;
        let ca = rcgen::CertifiedIssuer::self_signed(ca_params()?, key)?;
        write_public(&ca_path, &ca.pem())?;
        let key_pem = ca.key().serialize_pem();
        write_secret(&ca_key_path, &key_pem)?;
        rcgen::KeyPair::from_pem(&key_pem)?
    };
    let ca_pem = std::fs::read_to_string(&ca_path)?;
    let issuer = rcgen::Issuer::new(ca_params()?, ca_key);

    // The router's certificate, for the names clients use (re-issued every run, so a new
    // name takes effect; the authority clients trust does not change).
    let (router_cert, router_key) = leaf(
        &issuer,
        &fleet.router_names,
        "router",
        rcgen::ExtendedKeyUsagePurpose::ServerAuth,
    )?;

    // Passwords: kept, new ones for new names; names no longer in the fleet are dropped.
    let users_path = dir.join("users.txt");
    let old = read_pairs(&users_path, ':')?;
    let clients = fleet.clients()?;
    let mut users = String::new();
    let mut new_credentials = Vec::new();
    let mut passwords = BTreeMap::new();
    for c in &clients {
        let pw = match old.get(&c.name) {
            Some(p) => p.clone(),
            None => {
                new_credentials.push(c.name.clone());
                random_hex(24)?
            }
        };
        users.push_str(&format!("{}:{pw}\n", c.name));
        passwords.insert(c.name.clone(), pw);
    }
    write_secret(&users_path, &users)?;

    let max_msg = fleet.max_message_bytes;
    let mut router_tls = serde_json::json!({
        "listen_private_key_base64": b64(&router_key),
        "listen_certificate_base64": b64(&router_cert),
    });
    if fleet.mutual_tls {
        router_tls["root_ca_certificate_base64"] = b64(&ca_pem).into();
        router_tls["enable_mtls"] = true.into();
    }
    let router = serde_json::json!({
        "mode": "router",
        "listen": { "endpoints": fleet.listen },
        "scouting": { "multicast": { "enabled": false } },
        "transport": {
            "link": { "tls": router_tls, "rx": { "max_message_size": max_msg } },
            "auth": { "usrpwd": { "dictionary_file": installed.join("users.txt") } },
        },
        "access_control": fleet.access_control()?,
    });
    let router_path = dir.join("router.json5");
    write_secret(
        &router_path,
        &format!(
            "// zenoh router configuration written by `terrainmesh deploy acl` (see roles.md).\n{}\n",
            serde_json::to_string_pretty(&router)?
        ),
    )?;

    let mut client_paths = BTreeMap::new();
    for c in &clients {
        let mut tls = serde_json::json!({
            "root_ca_certificate_base64": b64(&ca_pem),
            "verify_name_on_connect": true,
        });
        if fleet.mutual_tls {
            let (cert, key) = leaf(
                &issuer,
                std::slice::from_ref(&c.name),
                &c.name,
                rcgen::ExtendedKeyUsagePurpose::ClientAuth,
            )?;
            tls["enable_mtls"] = true.into();
            tls["connect_certificate_base64"] = b64(&cert).into();
            tls["connect_private_key_base64"] = b64(&key).into();
        }
        let config = serde_json::json!({
            "mode": "client",
            "connect": { "endpoints": fleet.connect },
            "scouting": { "multicast": { "enabled": false } },
            "transport": {
                "link": { "tls": tls, "rx": { "max_message_size": max_msg } },
                "auth": { "usrpwd": { "user": c.name, "password": passwords[&c.name] } },
            },
        });
        let path = dir.join(format!("{}.json5", c.name));
        write_secret(
            &path,
            &format!(
                "// zenoh client configuration of `{}` (role {}), written by `terrainmesh deploy acl`.\n{}\n",
                c.name,
                c.role,
                serde_json::to_string_pretty(&config)?
            ),
        )?;
        client_paths.insert(c.name.clone(), path);
    }

    // Client files of names no longer in the fleet (their passwords are gone already).
    for entry in std::fs::read_dir(&dir).with_context(|| format!("{}", dir.display()))? {
        let path = entry?.path();
        let Some(stem) = path.file_stem().and_then(|s| s.to_str()) else {
            continue;
        };
        let ours = std::fs::read_to_string(&path)
            .is_ok_and(|t| t.starts_with("// zenoh client configuration of"));
        if path.extension().is_some_and(|e| e == "json5")
            && ours
            && !client_paths.contains_key(stem)
        {
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }

    // HTTP bearer tokens of the viewers: `ID TOKEN MAPS [admin]` (MAPS `*` or a comma list).
    let tokens_path = dir.join("http-tokens.txt");
    let old_tokens = read_tokens(&tokens_path)?;
    let mut tokens = String::from(
        "# The merger's HTTP bearer tokens (`--http-tokens`): ID TOKEN MAPS [admin], MAPS `*` or a comma list, admin: may delete them.\n",
    );
    for v in &fleet.viewers {
        let token = match old_tokens.get(&v.id) {
            Some(t) => t.clone(),
            None => random_hex(32)?,
        };
        let maps = if v.maps.is_empty() {
            "*".to_owned()
        } else {
            v.maps.join(",")
        };
        let admin = if v.admin { " admin" } else { "" };
        tokens.push_str(&format!("{} {token} {maps}{admin}\n", v.id));
    }
    write_secret(&tokens_path, &tokens)?;
    write_public(
        &dir.join("roles.md"),
        &format!(
            "# Roles of this fleet\n\nWritten by `terrainmesh deploy acl`; the router enforces \
             them (`router.json5`, `access_control`).\n\n{}\n## Clients\n\n{}\n",
            role_table()?,
            clients
                .iter()
                .map(|c| format!(
                    "- `{}` ({}): `{}.json5`{}\n",
                    c.name,
                    c.role,
                    c.name,
                    c.grants
                        .first()
                        .filter(|_| c.role == "drone" || c.role == "viewer")
                        .map(|g| format!(", keys `{}`", g.key_exprs.join("`, `")))
                        .unwrap_or_default()
                ))
                .collect::<String>()
        ),
    )?;
    Ok(Generated {
        dir,
        router: router_path,
        clients: client_paths,
        http_tokens: tokens_path,
        new_credentials,
    })
}

/// The first endpoint the router of a generated folder listens on (read by zenoh's own
/// configuration parser).
pub fn router_listen(dir: &Path) -> Result<String> {
    let path = dir.join("router.json5");
    let config =
        zenoh::Config::from_file(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let endpoints: Vec<String> = serde_json::from_str(
        &config
            .get_json("listen/endpoints")
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?,
    )?;
    endpoints
        .into_iter()
        .next()
        .with_context(|| format!("{}: no listen endpoint", path.display()))
}

/// The tokens of an earlier run, by holder (none before the first run).
fn read_tokens(path: &Path) -> Result<BTreeMap<String, String>> {
    if !path.exists() {
        return Ok(BTreeMap::new());
    }
    let tokens = terrainmesh_merger::auth::HttpTokens::from_file(path)?;
    Ok(tokens
        .holders()
        .map(|(id, token)| (id.to_owned(), token.to_owned()))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fleets_with_bad_ids_or_plain_tcp_are_refused() {
        assert!(Fleet::from_toml("[[drones]]\nid = \"a/b\"\n").is_err());
        assert!(Fleet::from_toml("[[drones]]\nid = \"ingest\"\n").is_err());
        assert!(Fleet::from_toml("[[drones]]\nid = \"d\"\n[[viewers]]\nid = \"d\"\n").is_err());
        assert!(Fleet::from_toml("listen = [\"tcp/0.0.0.0:7447\"]\n").is_err());
        assert!(Fleet::from_toml("[[drones]]\nid = \"d\"\nmaps = [\"*\"]\n").is_err());
        assert!(Fleet::from_toml("[[drones]]\nid = \"d\"\ncolour = 1\n").is_err());
        let f = Fleet::from_toml("[[drones]]\nid = \"d-1\"\nmaps = [\"m\"]\n").expect("fleet");
        assert_eq!(f.clients().expect("clients").len(), 4);
        let dir = std::env::temp_dir().join(format!("tm-deploy-unit-{}", std::process::id()));
        let g = generate(&f, &dir).expect("generate");
        assert_eq!(router_listen(&g.dir).expect("listen"), "tls/0.0.0.0:7447");
        let _cleanup = std::fs::remove_dir_all(&dir); // best effort
    }

    #[test]
    fn the_shipped_fleets_parse() {
        for (text, clients) in [
            (include_str!("../deploy/fleet.toml"), 3 + 2 + 2),
            (include_str!("../deploy/k8s/fleet.toml"), 3 + 1 + 1),
        ] {
            let f = Fleet::from_toml(text).expect("fleet");
            assert!(f.mutual_tls);
            assert_eq!(f.clients().expect("clients").len(), clients);
            let acl = f.access_control().expect("acl");
            assert_eq!(acl["default_permission"], "deny");
        }
    }

    #[test]
    fn a_drone_may_only_query_its_own_keyframe_keys() {
        let g = grants("drone", "d7", &["north".into(), "south".into()]).expect("grants");
        let keys: BTreeSet<_> = g.iter().flat_map(|g| g.key_exprs.clone()).collect();
        assert_eq!(
            keys,
            BTreeSet::from([
                "terrainmesh/v1/keyframes/north/d7".to_owned(),
                "terrainmesh/v1/keyframes/south/d7".to_owned(),
                keys::INGEST_ALIVE.to_owned(),
            ])
        );
        let msgs: BTreeSet<_> = g.iter().flat_map(|g| g.messages.iter().copied()).collect();
        assert_eq!(
            msgs,
            BTreeSet::from(["query", "reply", "liveliness_query", "liveliness_token"])
        );
        // Its liveliness grants cover ingest's token only.
        for g in g.iter().filter(|g| g.messages[0].starts_with("liveliness")) {
            assert_eq!(g.key_exprs, vec![keys::INGEST_ALIVE.to_owned()]);
        }
        // Only the merger may subscribe to meshes; no role but ingest receives keyframes.
        for role in ["drone", "viewer", "ingest", "worker"] {
            for g in grants(role, "x", &[]).expect("grants") {
                let meshes = g.key_exprs.iter().any(|k| k.contains("/meshes/"));
                assert!(!(meshes && g.flow == "egress"), "{role} receives meshes");
            }
        }
        for role in ["drone", "viewer", "worker", "merger"] {
            for g in grants(role, "x", &[]).expect("grants") {
                let kf = g.key_exprs.iter().any(|k| k.contains("/keyframes/"));
                assert!(
                    !(kf && g.messages.contains(&"query") && g.flow == "egress"),
                    "{role} receives keyframes"
                );
                assert!(
                    !(kf && g.messages.contains(&"declare_queryable")),
                    "{role} can answer drones"
                );
            }
        }
    }
}
