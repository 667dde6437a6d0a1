//! Box math: cxcywh <-> xyxy, area, IoU and generalised IoU, on plain `[f32; 4]` boxes (matcher,
//! evaluation) and on burn tensors `[n, 4]` (criterion). Follows DETR's `util/box_ops.py`.
//!
//! Boxes are either (cx, cy, w, h) or (x0, y0, x1, y1) with x right and y down, in any one unit
//! (normalised [0, 1] in the model, pixels in reports); IoU is unit-free. The one liberty taken: a
//! zero union or zero enclosing area divides by [`AREA_EPS`] instead of producing NaN (DETR asserts
//! valid boxes instead), so two degenerate boxes have IoU 0 and GIoU 0. Boxes of positive area are
//! unaffected as long as their areas exceed `AREA_EPS`.

use burn::prelude::*;

/// Smallest divisor used for a union or enclosing area (same unit as the boxes, squared).
pub const AREA_EPS: f32 = 1e-12;

/// (cx, cy, w, h) -> (x0, y0, x1, y1).
pub fn cxcywh_to_xyxy(b: [f32; 4]) -> [f32; 4] {
    let [cx, cy, w, h] = b;
    [cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h]
}

/// (x0, y0, x1, y1) -> (cx, cy, w, h).
pub fn xyxy_to_cxcywh(b: [f32; 4]) -> [f32; 4] {
    let [x0, y0, x1, y1] = b;
    [(x0 + x1) * 0.5, (y0 + y1) * 0.5, x1 - x0, y1 - y0]
}

/// Area of an (x0, y0, x1, y1) box: (x1 - x0) (y1 - y0), negative for an inverted box.
pub fn area_xyxy(b: [f32; 4]) -> f32 {
    (b[2] - b[0]) * (b[3] - b[1])
}

/// Intersection and union areas of two (x0, y0, x1, y1) boxes.
fn intersection_union(a: [f32; 4], b: [f32; 4]) -> (f32, f32) {
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    (inter, area_xyxy(a) + area_xyxy(b) - inter)
}

/// IoU of two (x0, y0, x1, y1) boxes: |A n B| / |A u B|, in [0, 1].
pub fn iou_xyxy(a: [f32; 4], b: [f32; 4]) -> f32 {
    let (inter, union) = intersection_union(a, b);
    inter / union.max(AREA_EPS)
}

/// Generalised IoU (Rezatofighi et al. 2019) of two (x0, y0, x1, y1) boxes:
/// IoU - (|C| - |A u B|) / |C|, with C the smallest box enclosing both; in [-1, 1].
pub fn generalized_iou_xyxy(a: [f32; 4], b: [f32; 4]) -> f32 {
    let (inter, union) = intersection_union(a, b);
    let iou = inter / union.max(AREA_EPS);
    let enclosing = area_xyxy([
        a[0].min(b[0]),
        a[1].min(b[1]),
        a[2].max(b[2]),
        a[3].max(b[3]),
    ]);
    iou - (enclosing - union) / enclosing.max(AREA_EPS)
}

/// Generalised IoU of two (cx, cy, w, h) boxes (converts, then [`generalized_iou_xyxy`]).
pub fn generalized_iou_cxcywh(a: [f32; 4], b: [f32; 4]) -> f32 {
    generalized_iou_xyxy(cxcywh_to_xyxy(a), cxcywh_to_xyxy(b))
}

/// `[n, 4]` (cx, cy, w, h) -> `[n, 4]` (x0, y0, x1, y1); differentiable.
pub fn cxcywh_to_xyxy_tensor(boxes: Tensor<2>) -> Tensor<2> {
    let [n, _] = boxes.dims();
    let centre = boxes.clone().narrow(1, 0, 2); // [n, 2]
    let half = boxes.narrow(1, 2, 2) * 0.5; // [n, 2]
    let out = Tensor::cat(vec![centre.clone() - half.clone(), centre + half], 1);
    debug_assert_eq!(out.dims(), [n, 4]);
    out
}

/// Area of `[n, 4]` (x0, y0, x1, y1) boxes -> `[n]`.
pub fn area_xyxy_tensor(boxes: Tensor<2>) -> Tensor<1> {
    let wh = boxes.clone().narrow(1, 2, 2) - boxes.narrow(1, 0, 2); // [n, 2]
    let w = wh.clone().narrow(1, 0, 1);
    let h = wh.narrow(1, 1, 1);
    (w * h).squeeze_dim(1)
}

/// Elementwise generalised IoU of `a[i]` and `b[i]`, both `[n, 4]` (x0, y0, x1, y1) -> `[n]`;
/// differentiable (the criterion's GIoU loss is `1 - this`).
pub fn generalized_iou_elementwise(a: Tensor<2>, b: Tensor<2>) -> Tensor<1> {
    let [n, _] = a.dims();
    assert_eq!(
        b.dims(),
        [n, 4],
        "generalized_iou_elementwise: a is [{n}, 4], b must match"
    );
    let area_a = area_xyxy_tensor(a.clone()); // [n]
    let area_b = area_xyxy_tensor(b.clone()); // [n]
    let a_lo = a.clone().narrow(1, 0, 2);
    let a_hi = a.narrow(1, 2, 2);
    let b_lo = b.clone().narrow(1, 0, 2);
    let b_hi = b.narrow(1, 2, 2);
    let inter_wh =
        (a_hi.clone().min_pair(b_hi.clone()) - a_lo.clone().max_pair(b_lo.clone())).clamp_min(0.0); // [n, 2]
    let inter = product_of_columns(inter_wh); // [n]
    let union = area_a + area_b - inter.clone();
    let iou = inter / union.clone().clamp_min(AREA_EPS);
    let enclosing_wh = a_hi.max_pair(b_hi) - a_lo.min_pair(b_lo); // [n, 2]
    let enclosing = product_of_columns(enclosing_wh); // [n]
    iou - (enclosing.clone() - union) / enclosing.clamp_min(AREA_EPS)
}

/// Pairwise generalised IoU of `a` `[n, 4]` and `b` `[m, 4]`, both (x0, y0, x1, y1) -> `[n, m]`;
/// differentiable. Same formula as [`generalized_iou_xyxy`].
pub fn generalized_iou_pairwise(a: Tensor<2>, b: Tensor<2>) -> Tensor<2> {
    let [n, _] = a.dims();
    let [m, _] = b.dims();
    let area_a = area_xyxy_tensor(a.clone()).reshape([n, 1]);
    let area_b = area_xyxy_tensor(b.clone()).reshape([1, m]);
    let a_lo = a.clone().narrow(1, 0, 2).reshape([n, 1, 2]);
    let a_hi = a.narrow(1, 2, 2).reshape([n, 1, 2]);
    let b_lo = b.clone().narrow(1, 0, 2).reshape([1, m, 2]);
    let b_hi = b.narrow(1, 2, 2).reshape([1, m, 2]);
    let a_hi = a_hi.expand([n, m, 2]);
    let a_lo = a_lo.expand([n, m, 2]);
    let b_hi = b_hi.expand([n, m, 2]);
    let b_lo = b_lo.expand([n, m, 2]);
    let inter_wh =
        (a_hi.clone().min_pair(b_hi.clone()) - a_lo.clone().max_pair(b_lo.clone())).clamp_min(0.0); // [n, m, 2]
    let inter = product_of_last(inter_wh); // [n, m]
    let union = area_a + area_b - inter.clone(); // [n, m]
    let iou = inter / union.clone().clamp_min(AREA_EPS);
    let enclosing = product_of_last(a_hi.max_pair(b_hi) - a_lo.min_pair(b_lo)); // [n, m]
    iou - (enclosing.clone() - union) / enclosing.clamp_min(AREA_EPS)
}

/// `[n, 2]` -> `[n]`: column 0 times column 1.
fn product_of_columns(wh: Tensor<2>) -> Tensor<1> {
    (wh.clone().narrow(1, 0, 1) * wh.narrow(1, 1, 1)).squeeze_dim(1)
}

/// `[n, m, 2]` -> `[n, m]`: last-axis element 0 times element 1.
fn product_of_last(wh: Tensor<3>) -> Tensor<2> {
    (wh.clone().narrow(2, 0, 1) * wh.narrow(2, 1, 1)).squeeze_dim(2)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn round_trip_cxcywh_xyxy() {
        let b = [0.3, 0.6, 0.2, 0.1];
        let x = cxcywh_to_xyxy(b);
        assert!(close(x[0], 0.2, 1e-6) && close(x[1], 0.55, 1e-6));
        assert!(close(x[2], 0.4, 1e-6) && close(x[3], 0.65, 1e-6));
        let back = xyxy_to_cxcywh(x);
        for (u, v) in back.iter().zip(b) {
            assert!(close(*u, v, 1e-6));
        }
    }

    #[test]
    fn iou_and_giou_of_known_boxes() {
        // A = [0,0,2,2], B = [1,1,3,3]: inter 1, union 7, enclosing [0,0,3,3] = 9.
        let a = [0.0, 0.0, 2.0, 2.0];
        let b = [1.0, 1.0, 3.0, 3.0];
        assert!(close(iou_xyxy(a, b), 1.0 / 7.0, 1e-6));
        assert!(close(
            generalized_iou_xyxy(a, b),
            1.0 / 7.0 - 2.0 / 9.0,
            1e-6
        ));
        // Disjoint: A = [0,0,1,1], B = [2,0,3,1]: IoU 0, union 2, enclosing 3 -> GIoU = -1/3.
        let c = [2.0, 0.0, 3.0, 1.0];
        let unit = [0.0, 0.0, 1.0, 1.0];
        assert_eq!(iou_xyxy(unit, c), 0.0);
        assert!(close(generalized_iou_xyxy(unit, c), -1.0 / 3.0, 1e-6));
        // Identical boxes: 1; the far limit approaches -1.
        assert!(close(generalized_iou_xyxy(a, a), 1.0, 1e-6));
        let far = [1000.0, 1000.0, 1001.0, 1001.0];
        assert!(generalized_iou_xyxy(unit, far) < -0.99);
        // Symmetric.
        assert_eq!(generalized_iou_xyxy(a, b), generalized_iou_xyxy(b, a));
    }

    #[test]
    fn degenerate_boxes_give_finite_values() {
        let p = [0.5, 0.5, 0.5, 0.5];
        assert_eq!(iou_xyxy(p, p), 0.0);
        assert_eq!(generalized_iou_xyxy(p, p), 0.0);
        let a = [0.0, 0.0, 1.0, 1.0];
        assert!(generalized_iou_xyxy(a, p).is_finite());
    }

    fn tensor2(rows: &[[f32; 4]], device: &Device) -> Tensor<2> {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::<1>::from_floats(flat.as_slice(), device).reshape([rows.len(), 4])
    }

    #[test]
    fn tensor_versions_equal_plain_versions() {
        let _rng = crate::test_rng::lock();
        let device = Device::flex();
        let a_cxcywh = [
            [0.5, 0.5, 0.4, 0.2],
            [0.2, 0.3, 0.1, 0.3],
            [0.7, 0.8, 0.3, 0.3],
        ];
        let b_cxcywh = [[0.45, 0.55, 0.3, 0.3], [0.9, 0.1, 0.1, 0.1]];
        let a = cxcywh_to_xyxy_tensor(tensor2(&a_cxcywh, &device));
        let b = cxcywh_to_xyxy_tensor(tensor2(&b_cxcywh, &device));
        let a_plain: Vec<[f32; 4]> = a_cxcywh.iter().map(|&x| cxcywh_to_xyxy(x)).collect();
        let b_plain: Vec<[f32; 4]> = b_cxcywh.iter().map(|&x| cxcywh_to_xyxy(x)).collect();
        let xyxy: Vec<f32> = a
            .clone()
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32 data");
        for (i, row) in a_plain.iter().enumerate() {
            for k in 0..4 {
                assert!(close(xyxy[i * 4 + k], row[k], 1e-6));
            }
        }
        let pairwise: Vec<f32> = generalized_iou_pairwise(a.clone(), b.clone())
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32 data");
        assert_eq!(pairwise.len(), 6);
        for i in 0..3 {
            for j in 0..2 {
                let want = generalized_iou_xyxy(a_plain[i], b_plain[j]);
                assert!(close(pairwise[i * 2 + j], want, 1e-6), "({i},{j})");
            }
        }
        let a2 = a.narrow(0, 0, 2);
        let elementwise: Vec<f32> = generalized_iou_elementwise(a2, b)
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32 data");
        for i in 0..2 {
            let want = generalized_iou_xyxy(a_plain[i], b_plain[i]);
            assert!(close(elementwise[i], want, 1e-6), "{i}");
        }
        let areas: Vec<f32> = area_xyxy_tensor(cxcywh_to_xyxy_tensor(tensor2(&a_cxcywh, &device)))
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32 data");
        assert!(close(areas[0], 0.08, 1e-6) && close(areas[1], 0.03, 1e-6));
    }
}
