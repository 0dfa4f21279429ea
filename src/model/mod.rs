//! The DA3 network, box by box: backbone (DINOv2 + cross-view attention), heads (DualDPT / DPT / GSDPT),
//! camera decoder and encoder, Gaussian adapter.
