//! The convolutions of a DETR-R50 training step, one at a time on Flex: forward, input gradient and
//! weight gradient of every distinct convolution of ResNet-50 at one image size, called through
//! burn's backend trait (no autodiff, no other op around them). Prints figures; asserts nothing.
//! PyTorch's side of the comparison, the same shapes through `aten::convolution_backward`, and the
//! table of both: `scripts/bench_conv.py`, which runs this binary.
//!
//! `cargo run --release -p detr-pose-model --example bench_conv -- [height] [width] [reps]`
//!
//! One `CONV` line per distinct convolution: name, how many of it the network has, input channels,
//! output channels, kernel, stride, padding, input height and width, then the median seconds of the
//! forward, the input gradient and the weight gradient (`-` where DETR's step needs none: the stem
//! and `layer1` are frozen, and the first trained layer's input needs no gradient).

use std::time::Instant;

use burn::tensor::TensorData;
use burn_backend::ops::{ConvOptions, ModuleOps};
use burn_flex::{Flex, FlexTensor};

/// One distinct convolution of the network and how the step uses it.
struct Conv {
    name: &'static str,
    count: usize,
    c_in: usize,
    c_out: usize,
    kernel: usize,
    stride: usize,
    height: usize,
    width: usize,
    /// The step needs this layer's weight gradient (it is trained).
    weight_grad: bool,
    /// The step needs its input gradient (something before it is trained).
    input_grad: bool,
}

impl Conv {
    fn padding(&self) -> usize {
        self.kernel / 2
    }
    fn out_size(&self, side: usize) -> usize {
        (side + 2 * self.padding() - self.kernel) / self.stride + 1
    }
}

/// torchvision's ResNet-50 (v1.5: the stride in the 3x3) at `height x width`, with DETR's frozen
/// stem and `layer1`, and DETR's 1x1 input projection to 256 channels.
fn resnet50(height: usize, width: usize) -> Vec<Conv> {
    let conv =
        |name, count, c_in, c_out, kernel, stride, (h, w): (usize, usize), trained, below| Conv {
            name,
            count,
            c_in,
            c_out,
            kernel,
            stride,
            height: h,
            width: w,
            weight_grad: trained,
            input_grad: below,
        };
    let half = |(h, w): (usize, usize)| (h.div_ceil(2), w.div_ceil(2));
    let s2 = half((height, width));
    let s4 = half(s2);
    let s8 = half(s4);
    let s16 = half(s8);
    let s32 = half(s16);
    vec![
        conv("stem 7x7/2", 1, 3, 64, 7, 2, (height, width), false, false),
        conv("layer1 1x1 64-64", 1, 64, 64, 1, 1, s4, false, false),
        conv("layer1 1x1 256-64", 2, 256, 64, 1, 1, s4, false, false),
        conv("layer1 3x3 64", 3, 64, 64, 3, 1, s4, false, false),
        conv("layer1 1x1 64-256", 3, 64, 256, 1, 1, s4, false, false),
        conv("layer1 down 64-256", 1, 64, 256, 1, 1, s4, false, false),
        // layer2's first block reads layer1's output, which needs no gradient
        conv("layer2 1x1 256-128", 1, 256, 128, 1, 1, s4, true, false),
        conv("layer2 3x3/2 128", 1, 128, 128, 3, 2, s4, true, true),
        conv("layer2 down 256-512/2", 1, 256, 512, 1, 2, s4, true, false),
        conv("layer2 1x1 512-128", 3, 512, 128, 1, 1, s8, true, true),
        conv("layer2 3x3 128", 3, 128, 128, 3, 1, s8, true, true),
        conv("layer2 1x1 128-512", 4, 128, 512, 1, 1, s8, true, true),
        conv("layer3 1x1 512-256", 1, 512, 256, 1, 1, s8, true, true),
        conv("layer3 3x3/2 256", 1, 256, 256, 3, 2, s8, true, true),
        conv("layer3 down 512-1024/2", 1, 512, 1024, 1, 2, s8, true, true),
        conv("layer3 1x1 1024-256", 5, 1024, 256, 1, 1, s16, true, true),
        conv("layer3 3x3 256", 5, 256, 256, 3, 1, s16, true, true),
        conv("layer3 1x1 256-1024", 6, 256, 1024, 1, 1, s16, true, true),
        conv("layer4 1x1 1024-512", 1, 1024, 512, 1, 1, s16, true, true),
        conv("layer4 3x3/2 512", 1, 512, 512, 3, 2, s16, true, true),
        conv(
            "layer4 down 1024-2048/2",
            1,
            1024,
            2048,
            1,
            2,
            s16,
            true,
            true,
        ),
        conv("layer4 1x1 2048-512", 2, 2048, 512, 1, 1, s32, true, true),
        conv("layer4 3x3 512", 2, 512, 512, 3, 1, s32, true, true),
        conv("layer4 1x1 512-2048", 3, 512, 2048, 1, 1, s32, true, true),
        conv(
            "input_proj 1x1 2048-256",
            1,
            2048,
            256,
            1,
            1,
            s32,
            true,
            true,
        ),
    ]
}

/// A tensor of `shape` filled with values in [-1, 1) from a fixed integer hash.
fn filled(shape: &[usize], salt: u64) -> FlexTensor {
    let n: usize = shape.iter().product();
    let values: Vec<f32> = (0..n as u64)
        .map(|i| {
            let h = (i ^ salt).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
            h as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect();
    FlexTensor::from_data(TensorData::new(values, shape.to_vec()))
}

/// Median seconds of `reps` calls of `f` after one warm-up call.
fn median_s(reps: usize, mut f: impl FnMut() -> FlexTensor) -> f64 {
    std::hint::black_box(f());
    let mut times: Vec<f64> = (0..reps)
        .map(|_| {
            let start = Instant::now();
            std::hint::black_box(f());
            start.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let number =
        |i: usize, default: usize| args.get(i).and_then(|v| v.parse().ok()).unwrap_or(default);
    let (height, width, reps) = (number(1, 480), number(2, 640), number(3, 5));
    eprintln!(
        "Flex, {} rayon threads, ResNet-50 at {height}x{width}, batch 1, median of {reps}",
        rayon::current_num_threads()
    );
    let seconds = |s: Option<f64>| s.map_or("-".to_string(), |s| format!("{s:.5}"));
    for c in resnet50(height, width) {
        let p = c.padding();
        let options = ConvOptions::new([c.stride; 2], [p; 2], [1; 2], 1);
        let x = filled(&[1, c.c_in, c.height, c.width], 1);
        let w = filled(&[c.c_out, c.c_in, c.kernel, c.kernel], 2);
        let g = filled(&[1, c.c_out, c.out_size(c.height), c.out_size(c.width)], 3);
        let forward = median_s(reps, || {
            Flex::conv2d(x.clone(), w.clone(), None, options.clone())
        });
        let input_grad = c.input_grad.then(|| {
            median_s(reps, || {
                Flex::conv2d_x_backward(x.clone(), w.clone(), g.clone(), options.clone())
            })
        });
        let weight_grad = c.weight_grad.then(|| {
            median_s(reps, || {
                Flex::conv2d_weight_backward(x.clone(), w.clone(), g.clone(), options.clone())
            })
        });
        println!(
            "CONV {}|{}|{}|{}|{}|{}|{}|{}|{}|{:.5}|{}|{}",
            c.name,
            c.count,
            c.c_in,
            c.c_out,
            c.kernel,
            c.stride,
            p,
            c.height,
            c.width,
            forward,
            seconds(input_grad),
            seconds(weight_grad)
        );
    }
}
