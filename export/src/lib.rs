//! MetaView model export (issue #4): the meta-learned initialization and adaptation step as ONNX
//! plus a manifest. Not written yet; the crate holds the workspace place the design gives it.
