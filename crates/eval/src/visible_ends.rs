//! Which ends of a directed object can be seen (a bottle's neck and base), from its visible mask.
//!
//! A model can only tell a bottle's neck from its base where one of them shows: with both hidden
//! under other objects its heading's sign is a guess. To say how much of a reversed share is that,
//! eval's breakdown groups the found bottles by which ends are visible. Each end is read on its own
//! half of the projected axis:
//!
//! ```text
//! c = K t                                   the object frame's origin (its box centre), pixels
//! P_end = { c + s L (alpha u + beta u_perp) }   alpha in ALONG, beta in ACROSS; s = +1 head, -1 tail
//! visible(end) = |P_end in the visible mask| / |P_end| >= VISIBLE_SHARE
//! ```
//!
//! with `u` the annotation's unit heading (base -> neck), `L` its projected length `axis_px`, and
//! the points on the outer part of each half (where a neck and a base differ). `c` is the pose's
//! projection, not the box's centre, so that a cropped or half-hidden object keeps its own centre.

use detr_pose_dataset::coco::{Annotation, Camera, Rle};

/// Where an end's points lie along the axis, as fractions of the projected length from the centre.
pub const ALONG: [f64; 4] = [0.30, 0.36, 0.42, 0.48];

/// Where they lie across it, as fractions of the projected length.
pub const ACROSS: [f64; 3] = [-0.06, 0.0, 0.06];

/// An end counts as visible when at least this share of its points is in the visible mask.
pub const VISIBLE_SHARE: f64 = 0.25;

/// Which ends of a directed object show.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum VisibleEnds {
    /// Both the head (a bottle's neck) and the tail (its base).
    Both,
    /// The head only.
    HeadOnly,
    /// The tail only.
    TailOnly,
    /// Neither.
    Neither,
}

impl VisibleEnds {
    /// Every group, in report order.
    pub const ALL: [VisibleEnds; 4] = [Self::Both, Self::HeadOnly, Self::TailOnly, Self::Neither];

    /// The group's label in metrics.json and the report.
    pub fn label(self) -> &'static str {
        match self {
            Self::Both => "both ends",
            Self::HeadOnly => "head only",
            Self::TailOnly => "tail only",
            Self::Neither => "neither end",
        }
    }
}

/// A visible mask decoded from its RLE: `height x width`, column-major (COCO's order).
#[derive(Debug, Clone, PartialEq)]
pub struct Mask {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `1` where the object is visible, index `x * height + y`.
    pub values: Vec<u8>,
}

impl Mask {
    /// Decodes COCO's compressed RLE (hotcoco, pycocotools' algorithm); `None` for a string that is
    /// not a valid RLE of its size.
    pub fn decode(rle: &Rle) -> Option<Self> {
        let [height, width] = rle.size;
        let runs = hotcoco::mask::rle_from_string(&rle.counts, height, width).ok()?;
        Some(Self {
            height: height as usize,
            width: width as usize,
            values: hotcoco::mask::decode(&runs),
        })
    }

    /// Whether pixel `(x, y)` (rounded to the nearest) is visible; outside the image it is not.
    pub fn at(&self, x: f64, y: f64) -> bool {
        let (x, y) = (x.round(), y.round());
        if x < 0.0 || y < 0.0 || x >= self.width as f64 || y >= self.height as f64 {
            return false;
        }
        self.values[x as usize * self.height + y as usize] != 0
    }
}

/// Which ends of `annotation` show in `mask`, seen by `camera`; `None` without a pose, or for an
/// object behind the camera.
pub fn visible_ends(annotation: &Annotation, camera: &Camera, mask: &Mask) -> Option<VisibleEnds> {
    let t = annotation.pose?.t;
    if t[2] <= 0.0 {
        return None;
    }
    let centre = [
        camera.fx * t[0] / t[2] + camera.cx,
        camera.fy * t[1] / t[2] + camera.cy,
    ];
    let u = annotation.rotation;
    let perp = [-u[1], u[0]];
    let length = annotation.axis_px;
    let shows = |sign: f64| {
        let mut seen = 0usize;
        for alpha in ALONG {
            for beta in ACROSS {
                let x = centre[0] + sign * length * (alpha * u[0] + beta * perp[0]);
                let y = centre[1] + sign * length * (alpha * u[1] + beta * perp[1]);
                seen += usize::from(mask.at(x, y));
            }
        }
        seen as f64 >= VISIBLE_SHARE * (ALONG.len() * ACROSS.len()) as f64
    };
    Some(match (shows(1.0), shows(-1.0)) {
        (true, true) => VisibleEnds::Both,
        (true, false) => VisibleEnds::HeadOnly,
        (false, true) => VisibleEnds::TailOnly,
        (false, false) => VisibleEnds::Neither,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use detr_pose_dataset::coco::Pose;

    fn camera() -> Camera {
        Camera {
            fx: 100.0,
            fy: 100.0,
            cx: 50.0,
            cy: 40.0,
            width: 100,
            height: 80,
            depth_scale: 0.1,
        }
    }

    /// A bottle at the image centre pointing +x, 60 px long: its head half covers x 50..80.
    fn bottle() -> Annotation {
        Annotation {
            id: 1,
            image_id: 0,
            category_id: 1,
            bbox: [20.0, 35.0, 60.0, 10.0],
            area: 600.0,
            iscrowd: 0,
            segmentation: None,
            rotation: [1.0, 0.0],
            axis_px: 60.0,
            visibility: 1.0,
            pose: Some(Pose {
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                t: [0.0, 0.0, 1.0],
            }),
        }
    }

    /// A mask visible on the columns `x_range` of rows 35..45.
    fn mask(x_range: std::ops::Range<usize>) -> Mask {
        let (height, width) = (80, 100);
        let mut values = vec![0u8; height * width];
        for x in x_range {
            for y in 35..45 {
                values[x * height + y] = 1;
            }
        }
        Mask {
            height,
            width,
            values,
        }
    }

    #[test]
    fn each_end_is_read_on_its_own_half_of_the_axis() {
        let (b, c) = (bottle(), camera());
        assert_eq!(visible_ends(&b, &c, &mask(20..80)), Some(VisibleEnds::Both));
        // The head half alone (x >= 50): head only; the tail half alone: tail only.
        assert_eq!(
            visible_ends(&b, &c, &mask(50..80)),
            Some(VisibleEnds::HeadOnly)
        );
        assert_eq!(
            visible_ends(&b, &c, &mask(20..50)),
            Some(VisibleEnds::TailOnly)
        );
        // Only the middle shows: neither end.
        assert_eq!(
            visible_ends(&b, &c, &mask(35..65)),
            Some(VisibleEnds::Neither)
        );
        // Turned end for end, the same mask shows the other end.
        let turned = Annotation {
            rotation: [-1.0, 0.0],
            ..bottle()
        };
        assert_eq!(
            visible_ends(&turned, &c, &mask(50..80)),
            Some(VisibleEnds::TailOnly)
        );
        // No pose, no answer.
        let unposed = Annotation {
            pose: None,
            ..bottle()
        };
        assert_eq!(visible_ends(&unposed, &c, &mask(20..80)), None);
    }

    #[test]
    fn the_mask_decodes_from_cocos_compressed_rle() {
        // pycocotools' encoding of a 3 x 2 mask (column-major 0,1,1 | 0,0,1): runs 1,2,2,1.
        let runs = hotcoco::Rle {
            h: 3,
            w: 2,
            counts: vec![1, 2, 2, 1],
        };
        let rle = Rle {
            size: [3, 2],
            counts: hotcoco::mask::rle_to_string(&runs),
        };
        let mask = Mask::decode(&rle).expect("decodes");
        assert_eq!(mask.values, vec![0, 1, 1, 0, 0, 1]);
        assert!(mask.at(0.0, 1.0) && mask.at(1.0, 2.0) && !mask.at(1.0, 0.0));
        assert!(
            !mask.at(-1.0, 0.0) && !mask.at(0.0, 3.0),
            "outside the image"
        );
    }
}
