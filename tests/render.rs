//! `strata render` and the recording's `/scene`: a short lockstep set with contact is run
//! and drawn; the picture is checked against forward kinematics computed here, through
//! the camera the renderer reports. Also the renderer's refusals (not an MCAP file, no
//! Model, a time outside the recording).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use strata_core::kinematics::{forward_kinematics, frame_pose};
use strata_core::RobotModel;

mod common;

use common::{assert_gone, children, repo, start_run, wait_or_kill};

fn dir(test: &str) -> PathBuf {
    common::test_dir("render", test)
}

fn strata() -> Command {
    Command::new(env!("CARGO_BIN_EXE_strata"))
}

/// Width, height and RGB pixels of a PNG.
fn decode_png(path: &Path) -> (usize, usize, Vec<[u8; 3]>) {
    let decoder = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    let n = info.color_type.samples();
    assert!(n >= 3, "{:?}", info.color_type);
    let pixels = buf[..info.buffer_size()].chunks(n).map(|p| [p[0], p[1], p[2]]).collect();
    (info.width as usize, info.height as usize, pixels)
}

/// The arm's orange (any shade of it): red strong, green between, blue low.
fn arm_coloured(p: [u8; 3]) -> bool {
    let [r, g, b] = p.map(f64::from);
    r > 70.0 && g > 0.3 * r && g < 0.8 * r && b < 0.6 * g
}

fn project(p: &[[f64; 4]; 3], x: &nalgebra::Vector3<f64>) -> (f64, f64) {
    let h = [x.x, x.y, x.z, 1.0];
    let row = |i: usize| (0..4).map(|j| p[i][j] * h[j]).sum::<f64>();
    (row(0) / row(2), row(1) / row(2))
}

#[test]
fn a_short_contact_run_is_drawn_where_forward_kinematics_puts_the_arm() {
    let d = dir("contact");
    let out = d.join("out");
    let mut run =
        start_run(&d, &[&repo("deploy/surface_tracking.toml"), "--lockstep", "--set", "duration_s=2.0", "--no-plots", "--out", out.to_str().unwrap()]);
    let status = wait_or_kill(&mut run, Duration::from_secs(120)).expect("strata run did not finish");
    assert_eq!(status.code(), Some(0), "{}", std::fs::read_to_string(d.join("run.err")).unwrap_or_default());
    assert_gone(&children(&out));
    let recording = out.join("recording.mcap");

    // The recording: /scene with its schema, an entity for the scene's object (the
    // flexible surface, "surface") and the contact arrows; the States and the Model.
    let bytes = std::fs::read(&recording).unwrap();
    let (mut scene_times, mut surface_seen, mut arrows_seen) = (Vec::new(), false, false);
    let mut states: Vec<strata_schemas::State> = Vec::new();
    let mut model = None;
    for msg in mcap::MessageStream::new(&bytes).unwrap() {
        let msg = msg.unwrap();
        match msg.channel.topic.as_str() {
            "/scene" => {
                let schema = msg.channel.schema.as_ref().expect("/scene has a schema");
                assert_eq!(
                    (schema.name.as_str(), schema.encoding.as_str(), msg.channel.message_encoding.as_str()),
                    ("foxglove.SceneUpdate", "jsonschema", "json")
                );
                let s: serde_json::Value = serde_json::from_slice(&schema.data).expect("the schema is JSON");
                assert_eq!(s["title"], "foxglove.SceneUpdate");
                let v: serde_json::Value = serde_json::from_slice(&msg.data).expect("a scene update is JSON");
                for e in v["entities"].as_array().unwrap() {
                    assert_eq!(e["frame_id"], "world");
                    if e["id"] == "surface" {
                        surface_seen = true;
                        let size = &e["spheres"][0]["size"];
                        assert_eq!(
                            (size["x"].as_f64(), size["y"].as_f64(), size["z"].as_f64()),
                            (Some(2.0), Some(2.0), Some(2.0)),
                            "the plate is a ball of radius 1 m: {e}"
                        );
                    }
                    if e["id"] == "contact_forces" && !e["arrows"].as_array().unwrap().is_empty() {
                        arrows_seen = true;
                    }
                }
                let t = v["entities"][0]["metadata"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|kv| kv["key"] == "sim_time_s")
                    .expect("the simulated time in the metadata");
                scene_times.push(t["value"].as_str().unwrap().parse::<f64>().unwrap());
                // Stamped with the log time, as /tf is.
                assert_eq!(v["entities"][0]["timestamp"]["sec"].as_u64().unwrap(), msg.log_time / 1_000_000_000);
            }
            "strata/lwr/state" => states.push(strata_schemas::decode(&msg.data).unwrap()),
            "strata/lwr/model" => model = Some(strata_schemas::decode::<strata_schemas::Model>(&msg.data).unwrap()),
            _ => {}
        }
    }
    assert!(surface_seen && arrows_seen, "an entity for the surface and contact arrows on /scene");
    // One per 50 ms of simulated time (the first Truth after each 50 ms; a tick is 2 ms),
    // the time simulated.
    assert!(scene_times.len() >= 38 && scene_times[0] < 0.01, "{scene_times:?}");
    for w in scene_times.windows(2) {
        assert!(w[1] - w[0] > 0.05 - 1e-6 && w[1] - w[0] < 0.052 + 1e-6, "{scene_times:?}");
    }
    let model = model.expect("the Model is recorded");

    // Draw it at 1.5 s (in contact since ≈ 0.5 s).
    let at = 1.5;
    let o = strata().args(["render", recording.to_str().unwrap(), "--at", &at.to_string()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let png = out.join("render_1.5.png");
    let facts: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("render_1.5.json")).unwrap()).unwrap();

    // The State drawn is the recording's nearest to T, q and all.
    let nearest = states.iter().min_by(|a, b| (a.time - at).abs().total_cmp(&(b.time - at).abs())).unwrap();
    let q: Vec<f64> = facts["state"]["q"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert_eq!(q, nearest.q, "q in render_1.5.json is the State's");
    assert_eq!(facts["state"]["time"].as_f64(), Some(nearest.time));
    assert_eq!(facts["state"]["seq"].as_u64(), Some(nearest.seq));
    assert!(facts["scene_time"].as_f64().is_some_and(|t| t <= at && t > at - 0.06), "{facts}");

    // The picture: decodes, the stated size, not blank, the arm in it.
    let (w, h, pixels) = decode_png(&png);
    assert_eq!((w, h), (960, 720));
    let colours: std::collections::HashSet<[u8; 3]> = pixels.iter().copied().collect();
    assert!(colours.len() > 200, "looks blank: {} colours", colours.len());
    let arm_pixels = pixels.iter().filter(|p| arm_coloured(**p)).count();
    assert!(arm_pixels > 2000, "{arm_pixels} arm-coloured pixels");

    // The arm is where FK says: project link origins with the renderer's camera.
    let robot = RobotModel::from_urdf_str(&model.urdf, Some(&model.base_link), Some(&model.tool_link)).unwrap();
    let placements = forward_kinematics(&robot, &q);
    let base = model.base_pose.isometry();
    let p: [[f64; 4]; 3] = serde_json::from_value(facts["camera"]["world_to_pixel"].clone()).unwrap();
    for link in [model.tool_link.as_str(), "lwr_link_4", "lwr_link_2"] {
        let id = robot.frame_id(link).unwrap();
        let origin = (base * frame_pose(&robot, &placements, id)).translation.vector;
        let (u, v) = project(&p, &origin);
        assert!(u >= 8.0 && v >= 8.0 && u < w as f64 - 8.0 && v < h as f64 - 8.0, "{link} projects to ({u}, {v}), off the picture");
        let (mut arm, mut all) = (0, 0);
        for dy in -6i64..=6 {
            for dx in -6i64..=6 {
                if dx * dx + dy * dy > 36 {
                    continue;
                }
                let (x, y) = ((u as i64 + dx) as usize, (v as i64 + dy) as usize);
                all += 1;
                arm += arm_coloured(pixels[y * w + x]) as usize;
            }
        }
        assert!(arm * 10 >= all * 4, "{link} at ({u:.0}, {v:.0}): only {arm} of {all} pixels around it are arm-coloured");
    }
    // Sharper, at the tool: 1.5 cm behind the flange along the tool's z axis is inside
    // link 7 (arm); 5 cm in front of it (beyond the 2 cm tool sphere), and 6.5 cm to
    // either side across the axis (link 7 is 4 cm, link 6 5.5 cm in radius), is not.
    // At 2.2 m, 1 cm is about 4.5 pixels: a camera a few pixels off fails here.
    let tool = base * frame_pose(&robot, &placements, robot.tip);
    let axis = tool.rotation * nalgebra::Vector3::z();
    let across = (nalgebra::Vector3::z() - axis * axis.z).normalize();
    let around = |x: nalgebra::Vector3<f64>| {
        let (u, v) = project(&p, &x);
        let mut arm = Vec::new();
        for dy in -2i64..=2 {
            for dx in -2i64..=2 {
                arm.push(arm_coloured(pixels[(v as i64 + dy) as usize * w + (u as i64 + dx) as usize]));
            }
        }
        ((u, v), arm)
    };
    let origin = tool.translation.vector;
    let (at, inside) = around(origin - axis * 0.015);
    assert!(inside.iter().all(|a| *a), "1.5 cm behind the flange, at ({:.0}, {:.0}), is not all arm: {inside:?}", at.0, at.1);
    for (what, x) in [
        ("5 cm in front of the flange", origin + axis * 0.05),
        ("6.5 cm above the tool", origin + across * 0.065),
        ("6.5 cm below the tool", origin - across * 0.065),
    ] {
        let (at, outside) = around(x);
        assert!(outside.iter().all(|a| !*a), "{what}, at ({:.0}, {:.0}), is arm-coloured: {outside:?}", at.0, at.1);
    }
    // And the top-right corner is sky.
    assert!(!arm_coloured(pixels[80 * w + w - 20]));
    // The scene is drawn too: the plate (blue) and the contact arrow (red).
    let blue = pixels.iter().filter(|[r, g, b]| *b as i32 > *r as i32 + 40 && *b > *g).count();
    let red = pixels.iter().filter(|[r, g, b]| *r > 180 && *g < 70 && *b < 70).count();
    assert!(blue > 2000, "{blue} plate-coloured pixels");
    assert!(red > 20, "{red} arrow-coloured pixels");

    // A time outside the recording is refused with the range.
    let o = strata().args(["render", recording.to_str().unwrap(), "--at", "99"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(recording.to_str().unwrap()) && err.contains("outside the recorded States") && err.contains(" s to 2."), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn render_refuses_what_it_cannot_draw_and_names_the_file() {
    let d = dir("refusals");
    // Not an MCAP file.
    let text = d.join("notes.txt");
    std::fs::write(&text, "not a recording\n").unwrap();
    let o = strata().args(["render", text.to_str().unwrap(), "--at", "1"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(text.to_str().unwrap()) && err.contains("not an MCAP file"), "{err}");
    assert!(!d.join("render_1.png").exists());

    // A file that is not there.
    let missing = d.join("missing.mcap");
    let o = strata().args(["render", missing.to_str().unwrap(), "--at", "1"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(missing.to_str().unwrap()), "{err}");

    // An MCAP file without a Model.
    let bare = d.join("bare.mcap");
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(std::io::BufWriter::new(std::fs::File::create(&bare).unwrap()))
        .unwrap();
    let channel = w.add_channel(0, "strata/lwr/status", "strata-bincode", &Default::default()).unwrap();
    let header = mcap::records::MessageHeader { channel_id: channel, sequence: 0, log_time: 1, publish_time: 1 };
    w.write_to_known_channel(&header, b"\x03\x00\x09").unwrap();
    w.finish().unwrap();
    drop(w);
    let o = strata().args(["render", bare.to_str().unwrap(), "--at", "1"]).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(bare.to_str().unwrap()) && err.contains("no Model"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}
