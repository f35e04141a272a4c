//! The TerrainMesh sequence layout (REFERENCE.md, Dataset layout), read and written by one
//! loader so the authors' SensatUrban / WHU / STPLS3D sequences load too:
//!
//! ```text
//! SEQ/Images/NNNN.png         RGB 8-bit
//! SEQ/Depths/NNNN.png         16-bit, metres = value / 100, 0 = invalid
//! SEQ/Pcds_{500,...}/NNNN.png sparse depth, same encoding
//! SEQ/Sigmas_{500,...}/NNNN.png reported depth sigma of each sparse point, same encoding
//!                             (terrainmesh's addition, optional; at least 1 cm)
//! SEQ/Semantics_5/NNNN.png    8-bit class ids 0-4 (optional)
//! SEQ/poses.txt               `idx tx ty tz qx qy qz qw`, world_from_camera, TUM order
//! SEQ/camera.json             intrinsics and provenance (terrainmesh's addition, optional)
//! ```

use crate::{DatasetError, io};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use terrainmesh_geometry::camera::parse_tum_poses;
use terrainmesh_geometry::{DepthImage, Image, Intrinsics, Pose, SparsePoint};

pub const IMAGES: &str = "Images";
pub const DEPTHS: &str = "Depths";
pub const SEMANTICS: &str = "Semantics_5";
pub const POSES: &str = "poses.txt";
pub const CAMERA: &str = "camera.json";

/// Folder name of the sparse depth images with `count` points.
pub fn pcds_dir(count: usize) -> String {
    format!("Pcds_{count}")
}

/// Folder name of the sparse points' reported sigmas with `count` points.
pub fn sigmas_dir(count: usize) -> String {
    format!("Sigmas_{count}")
}

/// `camera.json`: intrinsics plus how the sequence was made.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SequenceInfo {
    pub intrinsics: Intrinsics,
    /// Free-form provenance: source, flight plan, noise model, seed.
    #[serde(default)]
    pub provenance: serde_json::Value,
}

/// One frame of a sequence.
#[derive(Debug, Clone)]
pub struct FrameEntry {
    /// File stem shared by the frame's images (e.g. `0007`).
    pub name: String,
    pub world_from_camera: Pose,
}

/// A sequence on disk.
#[derive(Debug, Clone)]
pub struct Sequence {
    pub root: PathBuf,
    pub intrinsics: Intrinsics,
    pub frames: Vec<FrameEntry>,
    /// Available sparse point counts (`Pcds_N` folders), ascending.
    pub sparse_counts: Vec<usize>,
    pub provenance: serde_json::Value,
}

fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))
}

impl Sequence {
    /// Where the sequence's frame lies on the globe, when it was rendered from LiDAR tiles
    /// of a known CRS (`camera.json`'s `provenance.globe`).
    pub fn globe_place(&self) -> Option<crate::lidar::GlobePlace> {
        serde_json::from_value(self.provenance.get("globe")?.clone()).ok()
    }

    /// Opens a sequence folder. Without `camera.json` the camera is taken as the paper's
    /// (f = image width, principal point at the centre) unless `intrinsics` is given.
    pub fn open(root: &Path, intrinsics: Option<Intrinsics>) -> Result<Self, DatasetError> {
        let images = root.join(IMAGES);
        if !images.is_dir() {
            return Err(DatasetError::Layout(format!(
                "{} has no {IMAGES}/ folder",
                root.display()
            )));
        }
        let mut names: Vec<String> = std::fs::read_dir(&images)
            .map_err(|e| DatasetError::io(&images, e))?
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                let p = e.path();
                (p.extension().and_then(|x| x.to_str()) == Some("png"))
                    .then(|| p.file_stem().and_then(|s| s.to_str()).map(str::to_string))
                    .flatten()
            })
            .collect();
        names.sort();
        if names.is_empty() {
            return Err(DatasetError::Layout(format!(
                "{} holds no PNG images",
                images.display()
            )));
        }
        let pose_path = if root.join(POSES).is_file() {
            root.join(POSES)
        } else {
            let txts: Vec<PathBuf> = std::fs::read_dir(root)
                .map_err(|e| DatasetError::io(root, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().and_then(|x| x.to_str()) == Some("txt"))
                .collect();
            match txts.as_slice() {
                [one] => one.clone(),
                _ => {
                    return Err(DatasetError::Layout(format!(
                        "{}: no {POSES} (and not exactly one .txt)",
                        root.display()
                    )));
                }
            }
        };
        let poses = parse_tum_poses(&read_text(&pose_path)?)?;
        let mut frames = Vec::with_capacity(names.len());
        for name in &names {
            let key = name.trim_start_matches('0');
            let pose = poses
                .iter()
                .find(|(idx, _)| idx == name || idx.trim_start_matches('0') == key)
                .map(|(_, p)| *p)
                .ok_or_else(|| {
                    DatasetError::Layout(format!(
                        "frame {name} has no pose in {}",
                        pose_path.display()
                    ))
                })?;
            frames.push(FrameEntry {
                name: name.clone(),
                world_from_camera: pose,
            });
        }
        let mut sparse_counts: Vec<usize> = std::fs::read_dir(root)
            .map_err(|e| DatasetError::io(root, e))?
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().to_str()?.strip_prefix("Pcds_")?.parse().ok())
            .collect();
        sparse_counts.sort_unstable();
        let (intr, provenance) = if root.join(CAMERA).is_file() {
            let info: SequenceInfo = serde_json::from_str(&read_text(&root.join(CAMERA))?)
                .map_err(|e| DatasetError::Layout(format!("{CAMERA}: {e}")))?;
            (info.intrinsics, info.provenance)
        } else {
            let first = io::read_rgb(&images.join(format!("{}.png", names[0])))?;
            (
                Intrinsics {
                    fx: first.width as f64,
                    fy: first.width as f64,
                    cx: first.width as f64 / 2.0,
                    cy: first.height as f64 / 2.0,
                    width: first.width,
                    height: first.height,
                },
                serde_json::Value::Null,
            )
        };
        let intrinsics = intrinsics.unwrap_or(intr);
        intrinsics.validate()?;
        Ok(Self {
            root: root.to_path_buf(),
            intrinsics,
            frames,
            sparse_counts,
            provenance,
        })
    }

    fn path(&self, dir: &str, i: usize) -> PathBuf {
        self.root
            .join(dir)
            .join(format!("{}.png", self.frames[i].name))
    }

    pub fn rgb(&self, i: usize) -> Result<Image<u8>, DatasetError> {
        io::read_rgb(&self.path(IMAGES, i))
    }

    pub fn depth(&self, i: usize) -> Result<DepthImage, DatasetError> {
        io::read_depth(&self.path(DEPTHS, i))
    }

    /// Sparse depth with `count` points, if that folder exists.
    pub fn sparse(&self, i: usize, count: usize) -> Result<DepthImage, DatasetError> {
        io::read_depth(&self.path(&pcds_dir(count), i))
    }

    /// Reported sigmas of the `count`-point set, `None` when the sequence has none.
    pub fn sigma(&self, i: usize, count: usize) -> Result<Option<DepthImage>, DatasetError> {
        let p = self.path(&sigmas_dir(count), i);
        if p.is_file() {
            io::read_depth(&p).map(Some)
        } else {
            Ok(None)
        }
    }

    /// The `count`-point keypoints of frame `i` and, when `with_sigma`, each point's
    /// reported sigma (an error when the sequence has no `Sigmas_N/`).
    pub fn keypoints(
        &self,
        i: usize,
        count: usize,
        with_sigma: bool,
    ) -> Result<(Vec<SparsePoint>, Option<Vec<f64>>), DatasetError> {
        let sparse = self.sparse(i, count)?;
        let sigma = match with_sigma {
            false => None,
            true => Some(self.sigma(i, count)?.ok_or_else(|| {
                DatasetError::Layout(format!(
                    "{} has no {}/",
                    self.root.display(),
                    sigmas_dir(count)
                ))
            })?),
        };
        io::sparse_points_with_sigma(&sparse, sigma.as_ref())
    }

    /// Ground-truth labels, `None` when the sequence has no `Semantics_5/`.
    pub fn semantics(&self, i: usize) -> Result<Option<Image<u8>>, DatasetError> {
        let p = self.path(SEMANTICS, i);
        if p.is_file() {
            io::read_labels(&p).map(Some)
        } else {
            Ok(None)
        }
    }
}

/// The data of one rendered keyframe.
#[derive(Debug, Clone)]
pub struct FrameData {
    pub rgb: Image<u8>,
    pub depth_m: DepthImage,
    pub labels: Option<Image<u8>>,
    /// `(count, sparse depth image)` per point count.
    pub sparse: Vec<(usize, DepthImage)>,
    /// `(count, reported sigma image)` per point count (at the sparse points' pixels).
    pub sigma: Vec<(usize, DepthImage)>,
    pub world_from_camera: Pose,
}

/// Writes a sequence frame by frame.
#[derive(Debug)]
pub struct SequenceWriter {
    root: PathBuf,
    poses: Vec<String>,
    info: SequenceInfo,
    count: usize,
}

impl SequenceWriter {
    pub fn create(root: &Path, info: SequenceInfo) -> Result<Self, DatasetError> {
        for d in [IMAGES, DEPTHS, SEMANTICS] {
            std::fs::create_dir_all(root.join(d)).map_err(|e| DatasetError::io(root.join(d), e))?;
        }
        Ok(Self {
            root: root.to_path_buf(),
            poses: Vec::new(),
            info,
            count: 0,
        })
    }

    /// Writes frame number `self.count` and returns its name.
    pub fn write(&mut self, frame: &FrameData) -> Result<String, DatasetError> {
        let name = format!("{:04}", self.count);
        let file = format!("{name}.png");
        io::write_rgb(&self.root.join(IMAGES).join(&file), &frame.rgb)?;
        io::write_depth(&self.root.join(DEPTHS).join(&file), &frame.depth_m)?;
        if let Some(l) = &frame.labels {
            io::write_gray(&self.root.join(SEMANTICS).join(&file), l)?;
        }
        for (count, img) in &frame.sparse {
            let dir = self.root.join(pcds_dir(*count));
            std::fs::create_dir_all(&dir).map_err(|e| DatasetError::io(&dir, e))?;
            io::write_depth(&dir.join(&file), img)?;
        }
        for (count, img) in &frame.sigma {
            let dir = self.root.join(sigmas_dir(*count));
            std::fs::create_dir_all(&dir).map_err(|e| DatasetError::io(&dir, e))?;
            let mut at_least_cm = img.clone();
            for v in &mut at_least_cm.data {
                if *v > 0.0 {
                    *v = v.max(0.01);
                }
            }
            io::write_depth(&dir.join(&file), &at_least_cm)?;
        }
        self.poses
            .push(frame.world_from_camera.to_tum_line(self.count));
        self.count += 1;
        Ok(name)
    }

    /// Writes the pose file and `camera.json`.
    pub fn finish(self) -> Result<PathBuf, DatasetError> {
        let poses = self.root.join(POSES);
        std::fs::write(&poses, self.poses.join("\n") + "\n")
            .map_err(|e| DatasetError::io(&poses, e))?;
        let cam = self.root.join(CAMERA);
        let json = serde_json::to_string_pretty(&self.info)
            .map_err(|e| DatasetError::Layout(e.to_string()))?;
        std::fs::write(&cam, json).map_err(|e| DatasetError::io(&cam, e))?;
        Ok(self.root)
    }
}

/// A one-frame folder shaped like `terrainmesh-demo`: `RGB.png`, `GT_Depth.png`,
/// `SparseDepth.png`, optional `GT_Semantics.png`.
#[derive(Debug, Clone)]
pub struct SingleFrame {
    pub rgb: Image<u8>,
    pub depth_m: DepthImage,
    pub sparse_m: DepthImage,
    pub labels: Option<Image<u8>>,
}

impl SingleFrame {
    pub fn open(dir: &Path) -> Result<Self, DatasetError> {
        let sem = dir.join("GT_Semantics.png");
        let frame = Self {
            rgb: io::read_rgb(&dir.join("RGB.png"))?,
            depth_m: io::read_depth(&dir.join("GT_Depth.png"))?,
            sparse_m: io::read_depth(&dir.join("SparseDepth.png"))?,
            labels: if sem.is_file() {
                Some(io::read_labels(&sem)?)
            } else {
                None
            },
        };
        if frame.depth_m.width != frame.rgb.width || frame.sparse_m.width != frame.rgb.width {
            return Err(DatasetError::Layout(
                "RGB, depth and sparse depth sizes differ".into(),
            ));
        }
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::generate::{RenderSettings, flight_poses, render_frame};
    use crate::procedural::{SceneParams, procedural_scene};
    use crate::sparse::NoiseModel;
    use terrainmesh_geometry::Intrinsics;

    #[test]
    fn sequence_round_trip() {
        let root = std::env::temp_dir().join(format!("terrainmesh-layout-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let hf = procedural_scene(&SceneParams {
            size_m: 160.0,
            cell_m: 0.5,
            seed: 2,
        });
        let k = Intrinsics::square(128, 128.0);
        let s = RenderSettings {
            intrinsics: k,
            plan: crate::flight::FlightPlan {
                frames: 3,
                altitude_m: 60.0,
                ..Default::default()
            },
            counts: vec![50, 100],
            noise: NoiseModel::Slam,
            noise_scale: 1.0,
            seed: 4,
        };
        let info = SequenceInfo {
            intrinsics: k,
            provenance: serde_json::json!({"test": true}),
        };
        let mut w = SequenceWriter::create(&root, info).expect("create");
        let mut written = Vec::new();
        for (i, pose) in flight_poses(&hf, &s).iter().enumerate() {
            let f = render_frame(&hf, &s, pose, i);
            w.write(&f).expect("write");
            written.push(f);
        }
        w.finish().expect("finish");
        let seq = Sequence::open(&root, None).expect("open");
        assert_eq!(seq.intrinsics, k);
        assert_eq!(seq.sparse_counts, vec![50, 100]);
        assert_eq!(seq.frames.len(), 3);
        for (i, f) in written.iter().enumerate() {
            assert_eq!(seq.rgb(i).expect("rgb"), f.rgb);
            assert_eq!(seq.semantics(i).expect("sem").as_ref(), f.labels.as_ref());
            let d = seq.depth(i).expect("depth");
            for (a, b) in d.data.iter().zip(&f.depth_m.data) {
                // 1 cm encoding.
                assert!((a - b).abs() <= 0.005 + 1e-4, "{a} vs {b}");
            }
            let sp = seq.sparse(i, 100).expect("sparse");
            assert_eq!(sp.data.iter().filter(|v| **v > 0.0).count(), 100);
            let (pts, sigma) = seq.keypoints(i, 100, true).expect("keypoints");
            let sigma = sigma.expect("sigma per point");
            assert_eq!(pts.len(), sigma.len());
            for (p, s) in pts.iter().zip(&sigma) {
                // SLAM's nominal sigma at the measured depth, 1 cm encoding.
                let want = crate::sparse::slam_sigma_m(p.depth_m).max(0.01);
                assert!((s - want).abs() < 0.006 + 0.01 * want, "{s} vs {want}");
            }
            let p = seq.frames[i].world_from_camera;
            assert!((p.translation_m - f.world_from_camera.translation_m).norm() < 1e-5);
            assert!(p.rotation.angle_to(&f.world_from_camera.rotation) < 1e-7);
        }
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn missing_pose_is_a_layout_error() {
        let root =
            std::env::temp_dir().join(format!("terrainmesh-layout-bad-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(root.join(IMAGES)).expect("mkdir");
        io::write_rgb(
            &root.join(IMAGES).join("0000.png"),
            &Image::filled(4, 4, 3, 9),
        )
        .expect("png");
        std::fs::write(root.join(POSES), "# no frames\n").expect("poses");
        let err = Sequence::open(&root, None).expect_err("no pose");
        assert!(err.to_string().contains("has no pose"), "{err}");
        let _ = std::fs::remove_dir_all(&root);
    }
}
