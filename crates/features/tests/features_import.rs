//! `model import` against PyTorch: SuperPoint-shaped checkpoints with random weights are written
//! by torch.save IN THE TEST (never real Magic Leap weights): Magic Leap's layout (zip and legacy
//! serialisation) and pytorch-superpoint's SuperPointNet_gauss2 layout with batch norm (a
//! `.pth.tar` with `model_state_dict`). Each is imported by our Rust reader into ONNX, run by ONNX
//! Runtime, and compared with PyTorch's forward pass to 1e-4. Needs torch: the export venv
//! (.endosfm/venv-export, scripts/models/export_xfeat.sh) or $ENDOSFM_TORCH_PYTHON.

mod common;

use std::path::{Path, PathBuf};

use endosfm_features::{import_superpoint, read_state_dict, SuperPointLayout};
use endosfm_features::{GrayFrame, SessionOptions};
use endosfm_features::{SuperPointConfig, SuperPointExtractor};

const SCRIPT: &str = r#"
import sys, torch, torch.nn as nn, numpy as np
out = sys.argv[1]
torch.manual_seed(0)
def c(i, o, k): return nn.Conv2d(i, o, k, padding=k // 2)
class ML(nn.Module):
    def __init__(s):
        super().__init__()
        for n, i, o, k in [("conv1a",1,64,3),("conv1b",64,64,3),("conv2a",64,64,3),("conv2b",64,64,3),("conv3a",64,128,3),("conv3b",128,128,3),("conv4a",128,128,3),("conv4b",128,128,3),("convPa",128,256,3),("convPb",256,65,1),("convDa",128,256,3),("convDb",256,256,1)]:
            setattr(s, n, c(i, o, k))
    def forward(s, x):
        r, p = torch.relu, nn.functional.max_pool2d
        x = r(s.conv1b(r(s.conv1a(x)))); x = p(x, 2)
        x = r(s.conv2b(r(s.conv2a(x)))); x = p(x, 2)
        x = r(s.conv3b(r(s.conv3a(x)))); x = p(x, 2)
        x = r(s.conv4b(r(s.conv4a(x))))
        return s.convPb(r(s.convPa(x))), s.convDb(r(s.convDa(x)))
class DC(nn.Module):  # pytorch-superpoint's double_conv: conv, BN, ReLU, conv, BN, ReLU in .conv
    def __init__(s, i, o): super().__init__(); s.conv = nn.Sequential(c(i, o, 3), nn.BatchNorm2d(o), nn.ReLU(), c(o, o, 3), nn.BatchNorm2d(o), nn.ReLU())
    def forward(s, x): return s.conv(x)
class Inc(nn.Module):
    def __init__(s, i, o): super().__init__(); s.conv = DC(i, o)
    def forward(s, x): return s.conv(x)
class Down(nn.Module):
    def __init__(s, i, o): super().__init__(); s.mpconv = nn.Sequential(nn.MaxPool2d(2), DC(i, o))
    def forward(s, x): return s.mpconv(x)
class G2(nn.Module):
    def __init__(s):
        super().__init__()
        s.inc, s.down1, s.down2, s.down3 = Inc(1, 64), Down(64, 64), Down(64, 128), Down(128, 128)
        s.convPa, s.bnPa, s.convPb, s.bnPb = c(128, 256, 3), nn.BatchNorm2d(256), c(256, 65, 1), nn.BatchNorm2d(65)
        s.convDa, s.bnDa, s.convDb, s.bnDb = c(128, 256, 3), nn.BatchNorm2d(256), c(256, 256, 1), nn.BatchNorm2d(256)
    def forward(s, x):
        x = s.down3(s.down2(s.down1(s.inc(x))))
        return s.bnPb(s.convPb(torch.relu(s.bnPa(s.convPa(x))))), s.bnDb(s.convDb(torch.relu(s.bnDa(s.convDa(x)))))
g2 = G2()
for m in g2.modules():
    if isinstance(m, nn.BatchNorm2d):
        m.running_mean.uniform_(-0.2, 0.2); m.running_var.uniform_(0.5, 2.0)
        m.weight.data.uniform_(0.5, 1.5); m.bias.data.uniform_(-0.1, 0.1)
ml = ML().eval(); g2 = g2.eval()
img = (torch.rand(1, 1, 40, 48) * 255).round() / 255
img.numpy().astype(np.float32).tofile(out + "/img.f32")
with torch.no_grad():
    for name, m in [("ml", ml), ("g2", g2)]:
        semi, desc = m(img)
        semi.numpy().astype(np.float32).tofile(out + f"/{name}_semi.f32")
        desc.numpy().astype(np.float32).tofile(out + f"/{name}_desc.f32")
torch.save(ml.state_dict(), out + "/ml_zip.pth")
torch.save(ml.state_dict(), out + "/ml_legacy.pth", _use_new_zipfile_serialization=False)
torch.save({"n_iter": 1000, "model_state_dict": g2.state_dict(), "loss": 0.5}, out + "/g2.pth.tar")
half = {k: v.half() for k, v in ml.state_dict().items()}
torch.save(half, out + "/ml_half.pth")
bad = dict(ml.state_dict()); del bad["convDb.bias"]
torch.save(bad, out + "/ml_missing.pth")
"#;

fn torch_python() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ENDOSFM_TORCH_PYTHON") {
        return Some(PathBuf::from(p));
    }
    let p = common::workspace().join(".endosfm/venv-export/bin/python");
    p.is_file().then_some(p)
}

fn read_f32(p: &Path) -> Vec<f32> {
    std::fs::read(p)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

#[test]
fn imported_checkpoints_match_pytorch() {
    if !common::runtime_available("model import") {
        return;
    }
    let Some(py) = torch_python() else {
        eprintln!(
            "skipped: model import test needs torch (.endosfm/venv-export or ENDOSFM_TORCH_PYTHON)"
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = std::process::Command::new(py)
        .arg("-c")
        .arg(SCRIPT)
        .arg(d)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "torch script failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = read_f32(&d.join("img.f32"));
    let pixels: Vec<u8> = img.iter().map(|v| (v * 255.0).round() as u8).collect();
    let frame = GrayFrame::new(48, 40, &pixels).unwrap();
    for (file, reference, layout, tol) in [
        ("ml_zip.pth", "ml", SuperPointLayout::MagicLeap, 1e-4f32),
        ("ml_legacy.pth", "ml", SuperPointLayout::MagicLeap, 1e-4),
        ("g2.pth.tar", "g2", SuperPointLayout::Gauss2, 1e-4),
        // Half-precision weights: the weights are rounded to f16, so the match is looser (measured 2e-5).
        ("ml_half.pth", "ml", SuperPointLayout::MagicLeap, 1e-3),
    ] {
        let onnx = d.join(format!("{file}.onnx"));
        assert_eq!(
            import_superpoint(&d.join(file), &onnx).unwrap(),
            layout,
            "{file}"
        );
        let mut ex = SuperPointExtractor::open(
            &onnx,
            SuperPointConfig::default(),
            &SessionOptions::default(),
        )
        .unwrap();
        let (w, h, semi, desc) = ex.run_raw(&frame).unwrap();
        assert_eq!((w, h), (48, 40));
        let rs = read_f32(&d.join(format!("{reference}_semi.f32")));
        let rd = read_f32(&d.join(format!("{reference}_desc.f32")));
        let diff = |a: &[f32], b: &[f32]| {
            assert_eq!(a.len(), b.len());
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max)
        };
        let (ds, dd) = (diff(&semi, &rs), diff(&desc, &rd));
        eprintln!("{file}: semi max diff {ds:e}, desc max diff {dd:e}");
        assert!(ds < tol && dd < tol, "{file}: semi {ds}, desc {dd}");
    }
    // Bad input: a missing tensor is named; a truncated file is a format error.
    let e = import_superpoint(&d.join("ml_missing.pth"), &d.join("x.onnx"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing tensor 'convDb.bias'"), "{e}");
    let full = std::fs::read(d.join("ml_zip.pth")).unwrap();
    std::fs::write(d.join("cut.pth"), &full[..full.len() / 3]).unwrap();
    let e = read_state_dict(&d.join("cut.pth")).unwrap_err().to_string();
    assert!(
        e.contains("cut.pth") && e.contains("not a readable PyTorch checkpoint"),
        "{e}"
    );
    let e = read_state_dict(&d.join("img.f32")).unwrap_err().to_string();
    assert!(e.contains("img.f32"), "{e}");
}
