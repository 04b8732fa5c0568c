//! How openpi's observation keys map onto a model's cameras, state and prompt.
//!
//! Presets follow openpi's example clients (docs/openpi.md): LIBERO (`observation/image`,
//! `observation/wrist_image`, `observation/state`, `prompt`), DROID (two cameras, joint and gripper
//! positions concatenated) and ALOHA (`images` dict of CHW cameras, `state`). Camera slots map onto
//! the model's cameras in token order unless `--openpi-camera KEY=CAMERA` names them.

use std::collections::HashMap;

use a4a_proto::v1 as pb;

use super::msgpack::{Dtype, NdArray, Obj};

/// The observation layout a client speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// `examples/libero`: two HWC cameras, an 8-value state, a prompt.
    Libero,
    /// `examples/droid`: exterior + wrist cameras, joint (7) + gripper (1) positions.
    Droid,
    /// `examples/aloha_*`: `images` = {cam_high, cam_low, cam_left_wrist, cam_right_wrist} CHW, `state`.
    Aloha,
}

impl Preset {
    /// Camera keys, in the order they map onto the model's cameras. For ALOHA these are keys
    /// inside the `images` map.
    pub fn cameras(self) -> &'static [&'static str] {
        match self {
            Preset::Libero => &["observation/image", "observation/wrist_image"],
            Preset::Droid => &["observation/exterior_image_1_left", "observation/wrist_image_left"],
            Preset::Aloha => &["cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist"],
        }
    }

    /// State keys, concatenated in this order.
    pub fn state(self) -> &'static [&'static str] {
        match self {
            Preset::Libero => &["observation/state"],
            Preset::Droid => &["observation/joint_position", "observation/gripper_position"],
            Preset::Aloha => &["state"],
        }
    }

    fn images_map(self) -> Option<&'static str> {
        matches!(self, Preset::Aloha).then_some("images")
    }
}

/// The resolved mapping for one served model.
#[derive(Debug, Clone)]
pub struct KeyMap {
    preset: Preset,
    /// openpi camera key -> model camera name.
    cameras: Vec<(String, String)>,
    /// Prompt used when a request carries none (ALOHA clients send none).
    default_prompt: String,
}

/// A request the mapping refuses; `key` is the openpi key at fault.
#[derive(Debug, thiserror::Error)]
#[error("{key}: {reason}")]
pub struct KeyError {
    /// The openpi key.
    pub key: String,
    /// What is wrong.
    pub reason: String,
}

fn key_err(key: &str, reason: impl Into<String>) -> KeyError {
    KeyError { key: key.chars().take(64).collect(), reason: reason.into() }
}

impl KeyMap {
    /// The preset's camera slots onto `model_cameras` (token order), with explicit
    /// `KEY=CAMERA` overrides. A camera slot without a model camera is ignored.
    pub fn new(
        preset: Preset,
        model_cameras: &[String],
        overrides: &[(String, String)],
        default_prompt: String,
    ) -> Result<Self, String> {
        let mut cameras: Vec<(String, String)> =
            preset.cameras().iter().zip(model_cameras).map(|(k, c)| (k.to_string(), c.clone())).collect();
        for (key, camera) in overrides {
            if !model_cameras.contains(camera) {
                return Err(format!(
                    "--openpi-camera {key}={camera}: the model has no camera {camera:?}; it reads {model_cameras:?}"
                ));
            }
            cameras.retain(|(k, c)| k != key && c != camera);
            cameras.push((key.clone(), camera.clone()));
        }
        Ok(KeyMap { preset, cameras, default_prompt })
    }

    /// The camera mapping, openpi key -> model camera.
    pub fn cameras(&self) -> &[(String, String)] {
        &self.cameras
    }

    /// Builds the observation of a `PredictRequest` from a decoded openpi frame.
    pub fn observation(&self, frame: &Obj) -> Result<pb::Observation, KeyError> {
        let Obj::Map(entries) = frame else {
            return Err(key_err("<frame>", "an observation must be a map"));
        };
        let top: HashMap<&str, &Obj> = entries.iter().map(|(k, v)| (k.as_str(), v)).collect();
        let image_source: HashMap<&str, &Obj> = match self.preset.images_map() {
            Some(name) => match top.get(name) {
                Some(Obj::Map(inner)) => inner.iter().map(|(k, v)| (k.as_str(), v)).collect(),
                Some(_) => return Err(key_err(name, "must be a map of camera name -> image")),
                None => return Err(key_err(name, "missing")),
            },
            None => top.clone(),
        };
        if let Some(name) = self.preset.images_map() {
            // ALOHA: an unknown camera name is an error, as in openpi's aloha_policy.
            if let Some((k, _)) = image_source.iter().find(|(k, _)| !self.preset.cameras().contains(k)) {
                return Err(key_err(
                    &format!("{name}/{k}"),
                    format!("unknown camera; expected one of {:?}", self.preset.cameras()),
                ));
            }
        }
        let mut obs = pb::Observation::default();
        for (key, camera) in &self.cameras {
            match image_source.get(key.as_str()) {
                Some(Obj::Array(a)) => {
                    obs.images.insert(camera.clone(), image(a, key, self.preset == Preset::Aloha)?);
                }
                Some(_) => return Err(key_err(key, "an image must be an ndarray")),
                None => {} // optional cameras are masked by the model; required ones are refused there
            }
        }
        for key in self.preset.state() {
            match top.get(key) {
                Some(Obj::Array(a)) => {
                    if !matches!(
                        a.dtype,
                        Dtype::F16 | Dtype::F32 | Dtype::F64 | Dtype::I32 | Dtype::I64 | Dtype::U8 | Dtype::Bool
                    ) {
                        return Err(key_err(key, "state must be numeric"));
                    }
                    if a.shape.len() > 1 {
                        return Err(key_err(key, format!("state must be 1-D (or a scalar), got shape {:?}", a.shape)));
                    }
                    obs.state.extend(a.to_f32());
                }
                Some(Obj::Number(x)) => obs.state.push(*x as f32),
                Some(Obj::List(items)) => {
                    for (i, item) in items.iter().enumerate() {
                        match item {
                            Obj::Number(x) => obs.state.push(*x as f32),
                            _ => return Err(key_err(&format!("{key}[{i}]"), "state values must be numbers")),
                        }
                    }
                }
                Some(_) => return Err(key_err(key, "state must be an ndarray or a list of numbers")),
                None => return Err(key_err(key, "missing")),
            }
        }
        obs.instruction = match top.get("prompt") {
            Some(Obj::Str(s)) => s.clone(),
            Some(Obj::Bytes(b)) => {
                String::from_utf8(b.clone()).map_err(|_| key_err("prompt", "bytes are not UTF-8"))?
            }
            Some(Obj::Nil) | None => self.default_prompt.clone(),
            Some(_) => return Err(key_err("prompt", "must be a string")),
        };
        Ok(obs)
    }
}

/// An HWC (or CHW, as openpi's policies accept) uint8 or float image as raw RGB8.
fn image(a: &NdArray, key: &str, chw_always: bool) -> Result<pb::Image, KeyError> {
    let [d0, d1, d2] = a.shape[..] else {
        return Err(key_err(key, format!("an image must be 3-D (HWC or CHW), got shape {:?}", a.shape)));
    };
    let chw = chw_always || (d0 == 3 && d2 != 3);
    let (h, w, c) = if chw { (d1, d2, d0) } else { (d0, d1, d2) };
    if c != 3 {
        return Err(key_err(key, format!("an image must have 3 channels, got shape {:?}", a.shape)));
    }
    let (Ok(width), Ok(height)) = (u32::try_from(w), u32::try_from(h)) else {
        return Err(key_err(key, "image too large"));
    };
    let bytes: Vec<u8> = match a.dtype {
        Dtype::U8 => a.data.clone(),
        // openpi: float images are [0, 1] and become uint8 by 255 * x.
        Dtype::F16 | Dtype::F32 | Dtype::F64 => {
            a.to_f32().iter().map(|&x| (255.0 * x).clamp(0.0, 255.0) as u8).collect()
        }
        _ => return Err(key_err(key, format!("image dtype {} is not uint8 or float", a.dtype.numpy()))),
    };
    let data = if chw {
        let plane = h * w;
        let mut hwc = vec![0u8; bytes.len()];
        for p in 0..plane {
            for ch in 0..3 {
                hwc[p * 3 + ch] = bytes[ch * plane + p];
            }
        }
        hwc
    } else {
        bytes
    };
    Ok(pb::Image { data, encoding: pb::ImageEncoding::Rgb8 as i32, width, height })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn u8_array(shape: Vec<usize>, f: impl Fn(usize) -> u8) -> Obj {
        let n: usize = shape.iter().product();
        Obj::Array(NdArray { shape, dtype: Dtype::U8, data: (0..n).map(f).collect() })
    }

    fn f64_array(values: &[f64]) -> Obj {
        Obj::Array(NdArray {
            shape: vec![values.len()],
            dtype: Dtype::F64,
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        })
    }

    fn cams(names: &[&str]) -> Vec<String> {
        names.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn libero_maps_cameras_in_order_and_keeps_the_state() {
        let map = KeyMap::new(Preset::Libero, &cams(&["base", "wrist"]), &[], String::new()).unwrap();
        let frame = Obj::Map(vec![
            ("observation/image".into(), u8_array(vec![2, 2, 3], |i| i as u8)),
            ("observation/wrist_image".into(), u8_array(vec![2, 2, 3], |_| 7)),
            ("observation/state".into(), f64_array(&[0.5, -1.0])),
            ("prompt".into(), Obj::Str("pick".into())),
        ]);
        let obs = map.observation(&frame).unwrap();
        assert_eq!(obs.images["base"].data, (0..12).collect::<Vec<u8>>());
        assert_eq!((obs.images["base"].width, obs.images["base"].height), (2, 2));
        assert_eq!(obs.images["wrist"].data, vec![7; 12]);
        assert_eq!(obs.state, vec![0.5, -1.0]);
        assert_eq!(obs.instruction, "pick");
    }

    #[test]
    fn droid_concatenates_state_and_promotes_scalars() {
        let map = KeyMap::new(Preset::Droid, &cams(&["ext", "wrist"]), &[], String::new()).unwrap();
        let gripper = Obj::Array(NdArray { shape: vec![], dtype: Dtype::F64, data: 0.25f64.to_le_bytes().to_vec() });
        let frame = Obj::Map(vec![
            ("observation/joint_position".into(), f64_array(&[1.0; 7])),
            ("observation/gripper_position".into(), gripper),
            ("prompt".into(), Obj::Bytes(b"open".to_vec())),
        ]);
        let obs = map.observation(&frame).unwrap();
        assert_eq!(obs.state.len(), 8);
        assert_eq!(obs.state[7], 0.25);
        assert_eq!(obs.instruction, "open");
    }

    #[test]
    fn aloha_images_are_chw_and_unknown_cameras_refused() {
        let map = KeyMap::new(Preset::Aloha, &cams(&["top"]), &[], "Transfer cube".into()).unwrap();
        // CHW: channel c of pixel p holds 10 * c + p.
        let chw = u8_array(vec![3, 1, 2], |i| (10 * (i / 2) + i % 2) as u8);
        let frame = Obj::Map(vec![
            ("images".into(), Obj::Map(vec![("cam_high".into(), chw)])),
            ("state".into(), f64_array(&[0.0; 14])),
        ]);
        let obs = map.observation(&frame).unwrap();
        assert_eq!(obs.images["top"].data, vec![0, 10, 20, 1, 11, 21]);
        assert_eq!(obs.instruction, "Transfer cube");
        let bad = Obj::Map(vec![
            ("images".into(), Obj::Map(vec![("cam_side".into(), u8_array(vec![3, 1, 1], |_| 0))])),
            ("state".into(), f64_array(&[0.0; 14])),
        ]);
        assert_eq!(map.observation(&bad).unwrap_err().key, "images/cam_side");
    }

    #[test]
    fn bad_inputs_name_the_key() {
        let map = KeyMap::new(Preset::Libero, &cams(&["base"]), &[], String::new()).unwrap();
        let missing = Obj::Map(vec![("prompt".into(), Obj::Str("x".into()))]);
        assert_eq!(map.observation(&missing).unwrap_err().key, "observation/state");
        let flat = Obj::Map(vec![
            ("observation/image".into(), u8_array(vec![4, 4], |_| 0)),
            ("observation/state".into(), f64_array(&[0.0])),
        ]);
        assert_eq!(map.observation(&flat).unwrap_err().key, "observation/image");
        assert!(KeyMap::new(Preset::Libero, &cams(&["base"]), &[("k".into(), "nope".into())], String::new()).is_err());
    }

    #[test]
    fn overrides_replace_the_preset_slot() {
        let map = KeyMap::new(
            Preset::Libero,
            &cams(&["a", "b"]),
            &[("observation/wrist_image".into(), "a".into())],
            String::new(),
        )
        .unwrap();
        assert_eq!(map.cameras(), &[("observation/wrist_image".to_string(), "a".to_string())]);
    }
}
