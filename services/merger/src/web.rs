//! The browser pages the merger serves, compiled into the binary (nothing is fetched at
//! run time): `/` (the map list), `/maps/{map}/view` (the live 3D viewer) and `/static/*`
//! (the viewer's script and three.js 0.180.0, vendored from npm with its MIT licence in
//! `web/vendor/three/`).

/// One embedded file.
#[derive(Debug, Clone, Copy)]
pub struct Asset {
    pub content_type: &'static str,
    pub bytes: &'static [u8],
}

const JS: &str = "text/javascript; charset=utf-8";

/// The map list page.
pub const INDEX_HTML: &str = include_str!("../web/index.html");
/// The live viewer page (one per map; the script reads the map id from the path).
pub const VIEW_HTML: &str = include_str!("../web/view.html");

/// The file under `/static/` at `path`, if there is one.
pub fn asset(path: &str) -> Option<Asset> {
    let (content_type, bytes): (&str, &[u8]) = match path {
        "viewer.js" => (JS, include_bytes!("../web/viewer.js")),
        "auth.js" => (JS, include_bytes!("../web/auth.js")),
        "three/build/three.module.min.js" => (
            JS,
            include_bytes!("../web/vendor/three/build/three.module.min.js"),
        ),
        "three/build/three.core.min.js" => (
            JS,
            include_bytes!("../web/vendor/three/build/three.core.min.js"),
        ),
        "three/examples/jsm/loaders/GLTFLoader.js" => (
            JS,
            include_bytes!("../web/vendor/three/examples/jsm/loaders/GLTFLoader.js"),
        ),
        "three/examples/jsm/utils/BufferGeometryUtils.js" => (
            JS,
            include_bytes!("../web/vendor/three/examples/jsm/utils/BufferGeometryUtils.js"),
        ),
        "three/examples/jsm/controls/OrbitControls.js" => (
            JS,
            include_bytes!("../web/vendor/three/examples/jsm/controls/OrbitControls.js"),
        ),
        "three/LICENSE" => (
            "text/plain; charset=utf-8",
            include_bytes!("../web/vendor/three/LICENSE"),
        ),
        _ => return None,
    };
    Some(Asset {
        content_type,
        bytes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_module_the_pages_import_is_served() {
        // Relative imports inside the vendored modules resolve to served files.
        assert!(asset("three/build/three.module.min.js").is_some());
        let module = std::str::from_utf8(
            asset("three/build/three.module.min.js")
                .expect("three")
                .bytes,
        )
        .expect("utf-8");
        assert!(module.contains("./three.core.min.js"));
        let gltf = std::str::from_utf8(
            asset("three/examples/jsm/loaders/GLTFLoader.js")
                .expect("loader")
                .bytes,
        )
        .expect("utf-8");
        assert!(gltf.contains("'../utils/BufferGeometryUtils.js'"));
        assert!(asset("three/examples/jsm/utils/BufferGeometryUtils.js").is_some());
        for page in [VIEW_HTML, INDEX_HTML] {
            for src in page.split("src=\"").skip(1) {
                let path = src.split('"').next().unwrap_or_default();
                let path = path.strip_prefix("/static/").expect("a static path");
                assert!(asset(path).is_some(), "{path}");
            }
        }
        let viewer = std::str::from_utf8(asset("viewer.js").expect("viewer").bytes).expect("utf-8");
        for script in [viewer, INDEX_HTML] {
            for import in script.lines().filter(|l| l.starts_with("import ")) {
                if let Some(path) = import.split("'/static/").nth(1) {
                    let path = path.split('\'').next().unwrap_or_default();
                    assert!(asset(path).is_some(), "{path}");
                }
            }
        }
        assert!(viewer.contains("from '/static/auth.js'"));
        assert!(INDEX_HTML.contains("from '/static/auth.js'"));
        assert!(asset("../Cargo.toml").is_none());
    }
}
