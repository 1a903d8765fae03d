//! A wearer's labelled samples read back from the store: what fine-tuning trains on and what
//! the template refit fits.

use crate::store::Store;
use crate::CloudError;
use arrow::array::{
    Array, ArrayRef, BooleanArray, Float32Array, Float64Array, RecordBatch, StringArray,
};
use arrow::datatypes::{DataType, Field, Schema};
use exo_schemas::layout;
use std::sync::Arc;

/// A wearer's labelled samples as one batch for the trainer: `session`, `t_s`, the layout's
/// channels, `phase`, `phase_other`, `phase_rate`, `terrain`, `transition` (labelled rows only), and the
/// number of left heel strikes in them.
pub struct WearerData {
    /// The batch.
    pub batch: RecordBatch,
    /// Layout id.
    pub layout: String,
    /// Rate, Hz.
    pub rate_hz: f64,
    /// Labelled left strides.
    pub strides: u64,
}

/// Reads every labelled sample of `device` from the store.
pub fn wearer_data(store: &Store, fleet: &str, device: &str) -> Result<WearerData, CloudError> {
    let state = store.load_state()?;
    let sessions: Vec<_> = state
        .sessions
        .iter()
        .filter(|s| s.fleet == fleet && s.device == device && s.layout.is_some())
        .collect();
    let first = sessions.first().ok_or_else(|| {
        CloudError::query(
            "finetune",
            format!("no stored sessions of {fleet}/{device}"),
        )
    })?;
    let lid = first.layout.clone().expect("filtered");
    let l = layout(&lid)?;
    let rate_hz = first.rate_hz;
    let mut sess = Vec::new();
    let mut t = Vec::new();
    let mut ch: Vec<Vec<f32>> = vec![Vec::new(); l.n_channels()];
    let (mut phase, mut rate, mut terr, mut trans) = (vec![], vec![], vec![], vec![]);
    let mut other = vec![];
    let mut strides = 0u64;
    for m in sessions
        .iter()
        .filter(|m| m.layout.as_deref() == Some(lid.as_str()))
    {
        let dir = store.partition_dir(&format!("samples_{lid}"), m);
        let parts = crate::labels::relabel::parquet_parts(&dir);
        for p in parts {
            let f = std::fs::File::open(&p).map_err(CloudError::io(&p))?;
            let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
                .and_then(|b| b.build())
                .map_err(|e| CloudError::format(&p, e))?;
            for b in reader {
                let b = b.map_err(|e| CloudError::format(&p, e))?;
                let get = |n: &str| {
                    b.column_by_name(n)
                        .cloned()
                        .ok_or_else(|| CloudError::format(&p, format!("missing `{n}`")))
                };
                let f32s = |n: &str| -> Result<Float32Array, CloudError> {
                    get(n)?
                        .as_any()
                        .downcast_ref::<Float32Array>()
                        .cloned()
                        .ok_or_else(|| CloudError::format(&p, format!("`{n}` is not f32")))
                };
                let ph = f32s("phase")?;
                let po = f32s("phase_other")?;
                let pr = f32s("phase_rate")?;
                let ts = get("t_s")?
                    .as_any()
                    .downcast_ref::<Float64Array>()
                    .cloned()
                    .ok_or_else(|| CloudError::format(&p, "`t_s` is not f64"))?;
                let te = get("terrain")?
                    .as_any()
                    .downcast_ref::<StringArray>()
                    .cloned()
                    .ok_or_else(|| CloudError::format(&p, "`terrain` is not utf8"))?;
                let tr = get("transition")?
                    .as_any()
                    .downcast_ref::<BooleanArray>()
                    .cloned()
                    .ok_or_else(|| CloudError::format(&p, "`transition` is not bool"))?;
                let hs = get("heel_strike")?
                    .as_any()
                    .downcast_ref::<BooleanArray>()
                    .cloned()
                    .ok_or_else(|| CloudError::format(&p, "`heel_strike` is not bool"))?;
                let chans: Vec<Float32Array> = l
                    .channels
                    .iter()
                    .map(|c| f32s(&c.name))
                    .collect::<Result<_, _>>()?;
                for i in 0..b.num_rows() {
                    if ph.is_null(i) || pr.is_null(i) || te.is_null(i) {
                        continue;
                    }
                    sess.push(m.session.clone());
                    t.push(ts.value(i));
                    for (j, c) in chans.iter().enumerate() {
                        ch[j].push(c.value(i));
                    }
                    phase.push(ph.value(i));
                    other.push(if po.is_null(i) { f32::NAN } else { po.value(i) });
                    rate.push(pr.value(i));
                    terr.push(te.value(i).to_string());
                    trans.push(!tr.is_null(i) && tr.value(i));
                    strides += u64::from(!hs.is_null(i) && hs.value(i));
                }
            }
        }
    }
    let mut fields = vec![
        Field::new("session", DataType::Utf8, false),
        Field::new("t_s", DataType::Float64, false),
    ];
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(sess)),
        Arc::new(Float64Array::from(t)),
    ];
    for (c, v) in l.channels.iter().zip(ch) {
        fields.push(Field::new(&c.name, DataType::Float32, false));
        cols.push(Arc::new(Float32Array::from(v)));
    }
    fields.push(Field::new("phase", DataType::Float32, false));
    cols.push(Arc::new(Float32Array::from(phase)));
    fields.push(Field::new("phase_other", DataType::Float32, false));
    cols.push(Arc::new(Float32Array::from(other)));
    fields.push(Field::new("phase_rate", DataType::Float32, false));
    cols.push(Arc::new(Float32Array::from(rate)));
    fields.push(Field::new("terrain", DataType::Utf8, false));
    cols.push(Arc::new(StringArray::from(terr)));
    fields.push(Field::new("transition", DataType::Boolean, false));
    cols.push(Arc::new(BooleanArray::from(trans)));
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
        .map_err(|e| CloudError::query("finetune", e))?;
    Ok(WearerData {
        batch,
        layout: lid,
        rate_hz,
        strides,
    })
}
