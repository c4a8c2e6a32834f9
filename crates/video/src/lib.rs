//! endosfm-video: Video decoding through the ffmpeg CLI, frame selection, endoscope and specularity masks.
