//! (in progress) BEV-HD map rendering.

use super::pca::PcaBasis;
use super::{Extent, Scene, Waypoint};
use crate::error::{Error, Result};

/// Predicted trajectory colour (green, as in the paper's figures).
pub const PRED_COLOR: [u8; 3] = [40, 220, 60];
/// Ground-truth trajectory colour (orange, as in the paper's figures).
pub const GT_COLOR: [u8; 3] = [255, 150, 20];

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderConfig {
    pub image_size: u32,
    pub extent: Extent,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            image_size: 448,
            extent: Extent::default(),
        }
    }
}

impl RenderConfig {
    pub fn validate(&self) -> Result<()> {
        Ok(())
    }
}

#[derive(Debug, Clone)]
pub struct Rendered {
    pub image: image::RgbImage,
    pub explained_variance: [f32; 3],
    pub frozen_pca: bool,
    pub pca_ms: f64,
    pub render_ms: f64,
}

pub fn render_bev_hd(scene: &Scene, basis: Option<&PcaBasis>, cfg: &RenderConfig) -> Result<Rendered> {
    let _ = (scene, basis, cfg);
    Err(Error::Internal("render: not implemented yet".into()))
}

pub fn draw_trajectory(img: &mut image::RgbImage, cfg: &RenderConfig, traj: &[Waypoint], color: [u8; 3]) {
    let _ = (img, cfg, traj, color);
}

pub fn encode_png(img: &image::RgbImage) -> Result<Vec<u8>> {
    let _ = img;
    Err(Error::Internal("encode_png: not implemented yet".into()))
}
